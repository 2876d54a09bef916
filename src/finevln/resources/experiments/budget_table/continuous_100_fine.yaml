# Budget table: continuous policy, 100% of the training demonstrations, full FINE (both branches).
base: ../base_continuous.yaml
row: {policy: continuous, budget: 100, method: fine}
data: {budget: D100}
fine: {method: fine}
