# Budget table: discrete policy, 30% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 30, method: baseline}
data: {budget: D30}
fine: {method: baseline}
