# Branch ablation, 70%: full FINE (both branches, isolation mask).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine}
