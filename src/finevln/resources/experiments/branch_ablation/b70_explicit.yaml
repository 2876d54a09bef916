# Branch ablation, 70%: explicit landmark tokens only (L_exp through SGAD).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: explicit}
data: {budget: D70}
fine: {method: fine, implicit: false}
