# Branch ablation, 100%: full FINE (both branches, isolation mask).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: fine}
data: {budget: D100}
fine: {method: fine}
