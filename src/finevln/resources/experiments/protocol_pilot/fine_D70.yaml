# FINE at D70, lambda 0.07.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine, temperature: 0.07}
