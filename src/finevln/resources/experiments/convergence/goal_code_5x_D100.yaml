# The goal-code control at 5x the default updates (the same schedule and checkpoints as
# baseline_5x_D100): does an explicit goal navigate once the policy is trained longer?
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: goal_code_5x, recipe: "grounding pretraining + co-training, 5x updates"}
diagnose: {convergence: true}
data: {budget: D100, instruction: goal_code}
fine: {method: baseline}
train:
  steps: 4630
  keep_steps: [926, 1852, 2778, 4630]
