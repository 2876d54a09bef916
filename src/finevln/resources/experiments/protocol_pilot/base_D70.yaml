# The plain baseline at D70.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: baseline}
data: {budget: D70}
fine: {method: baseline}
