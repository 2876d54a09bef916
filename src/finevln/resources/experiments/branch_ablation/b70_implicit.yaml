# Branch ablation, 70%: implicit future token only (L_imp, InfoNCE).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: implicit}
data: {budget: D70}
fine: {method: fine, explicit: false}
