# The plain baseline at D100, single-room variant.
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 100, method: baseline}
data: {budget: D100}
fine: {method: baseline}
