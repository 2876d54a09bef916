# Design choices, 70%: full FINE as in the paper (reference row; the same run as budget_table/discrete_70_fine)
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine}
