# Budget table: continuous policy, 70% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_continuous.yaml
row: {policy: continuous, budget: 70, method: baseline}
data: {budget: D70}
fine: {method: baseline}
