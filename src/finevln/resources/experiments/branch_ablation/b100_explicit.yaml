# Branch ablation, 100%: explicit landmark tokens only (L_exp through SGAD).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: explicit}
data: {budget: D100}
fine: {method: fine, implicit: false}
