# Branch ablation, 100%: implicit future token only (L_imp, InfoNCE).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: implicit}
data: {budget: D100}
fine: {method: fine, explicit: false}
