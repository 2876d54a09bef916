# The D100 baseline (pre_co_D100 of recipe_search) at 10x its updates, seven checkpoints kept.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline_10x, recipe: "grounding pretraining + co-training, 10x updates"}
diagnose: {convergence: true}
data: {budget: D100}
fine: {method: baseline}
train:
  steps: 9260
  keep_steps: [463, 926, 1852, 2778, 4630, 6945, 9260]
