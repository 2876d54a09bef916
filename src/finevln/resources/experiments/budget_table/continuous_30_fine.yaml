# Budget table: continuous policy, 30% of the training demonstrations, full FINE (both branches).
base: ../base_continuous.yaml
row: {policy: continuous, budget: 30, method: fine}
data: {budget: D30}
fine: {method: fine}
