# Budget table: discrete policy, 100% of the training demonstrations, full FINE (both branches).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: fine}
data: {budget: D100}
fine: {method: fine}
