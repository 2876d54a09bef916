# Budget table, single-room variant: discrete policy, 70% of the training demonstrations, full FINE (both branches).
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine}
