# The plain baseline at D70, single-room variant.
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 70, method: baseline}
data: {budget: D70}
fine: {method: baseline}
