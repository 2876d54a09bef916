# FINE (not the baseline) on pre_co_ss2_D100's recipe and data, for comparison; lambda 0.07, the
# code's default when it ran (before results/protocol_pilot/ chose 0.2).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: pre_co_ss2_fine, recipe: "**FINE** (not the baseline) on pre_co_ss2's recipe and data"}
data: {root: data/shared2, budget: D100}
fine: {method: fine, temperature: 0.07}
diagnose: {pairs: true}
