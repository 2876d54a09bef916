# DAgger pilot: continuous policy, D100, full FINE (both branches); 3 DAgger rounds.
base: ../base_continuous.yaml
row: {policy: continuous, budget: 100, method: fine, recipe: "dagger 3 rounds, beta 0.75, sampled learner actions"}
data: {budget: D100}
fine: {method: fine}
dagger:
  rounds: 3
  beta: 0.75              # round i acts with the expert with probability 0.75 ** i (VLN-CE)
  updates_per_round: 0    # = round 0's update count (one epoch of D100: 926 at batch 32), every method alike
  learner: sample
  max_steps_factor: 2.0   # a rollout ends after twice its demonstration's frames
