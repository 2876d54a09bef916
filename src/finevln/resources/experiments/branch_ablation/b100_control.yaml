# Branch ablation, 100%: capacity-matched control (S + 1 FINE tokens attached, w_e = w_i = 0).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: control}
data: {budget: D100}
fine: {method: control}
