# Budget table: continuous policy, 70% of the training demonstrations, full FINE (both branches).
base: ../base_continuous.yaml
row: {policy: continuous, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine}
