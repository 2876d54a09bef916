# Budget table: continuous policy, 30% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_continuous.yaml
row: {policy: continuous, budget: 30, method: baseline}
data: {budget: D30}
fine: {method: baseline}
