# The D100 baseline (pre_co_D100 of recipe_search) at 5x its updates (4,630, one cosine schedule),
# four checkpoints kept: the first measured curve (issue 33); baseline_10x_D100 is its longer twin.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline_5x, recipe: "grounding pretraining + co-training, 5x updates"}
diagnose: {convergence: true}
data: {budget: D100}
fine: {method: baseline}
train:
  steps: 4630
  keep_steps: [926, 1852, 2778, 4630]
