# Budget table: discrete policy, 100% of the training demonstrations, plain baseline (no FINE tokens).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline}
data: {budget: D100}
fine: {method: baseline}
