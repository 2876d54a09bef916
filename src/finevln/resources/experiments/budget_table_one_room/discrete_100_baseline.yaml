# Budget table, single-room variant: discrete policy, 100% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 100, method: baseline}
data: {budget: D100}
fine: {method: baseline}
