# DAgger pilot: discrete policy, D100, plain baseline (no FINE tokens); 3 DAgger rounds.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline, recipe: "dagger 3 rounds, beta 0.75, sampled learner actions"}
data: {budget: D100}
fine: {method: baseline}
dagger:
  rounds: 3
  beta: 0.75              # round i acts with the expert with probability 0.75 ** i (VLN-CE)
  updates_per_round: 0    # = round 0's update count (one epoch of D100: 926 at batch 32), every method alike
  learner: sample
  max_steps_factor: 2.0   # a rollout ends after twice its demonstration's frames
