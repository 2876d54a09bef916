# Branch ablation, 70%: capacity-matched control (S + 1 FINE tokens attached, w_e = w_i = 0).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: control}
data: {budget: D70}
fine: {method: control}
