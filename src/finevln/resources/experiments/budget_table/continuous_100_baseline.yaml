# Budget table: continuous policy, 100% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_continuous.yaml
row: {policy: continuous, budget: 100, method: baseline}
data: {budget: D100}
fine: {method: baseline}
