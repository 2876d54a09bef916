# Budget table: discrete policy, 70% of the training demonstrations, full FINE (both branches).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine}
