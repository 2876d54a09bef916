# Budget table, single-room variant: discrete policy, 30% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 30, method: baseline}
data: {budget: D30}
fine: {method: baseline}
