# Budget table, single-room variant: discrete policy, 30% of the training demonstrations, full FINE (both branches).
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 30, method: fine}
data: {budget: D30}
fine: {method: fine}
