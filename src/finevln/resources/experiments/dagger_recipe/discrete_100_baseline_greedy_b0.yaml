# DAgger pilot: discrete policy, D100, plain baseline; rounds >= 1 roll out the learner alone
# (beta = 0: the expert only labels) acting greedily, as at evaluation. Why: on val_seen the greedy
# policies of rounds 0-1 end 44-47 of 100 episodes pressing FORWARD into a wall for 100+ steps,
# while round 1's rollouts at beta = 0.75 with sampled actions held 10 blocked FORWARD frames in
# 34,302 (results/dagger_pilot/README.md): the expert never labelled the states the policy fails in.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline, recipe: "dagger 3 rounds, beta 0, greedy learner actions"}
data: {budget: D100}
fine: {method: baseline}
dagger:
  rounds: 3
  beta: 0.0               # round i >= 1: the learner acts at every step; the expert labels every frame
  updates_per_round: 0    # = round 0's update count (one epoch of D100: 926 at batch 32)
  learner: greedy
  max_steps_factor: 2.0   # a rollout ends after twice its demonstration's frames
