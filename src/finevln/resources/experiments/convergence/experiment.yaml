# The convergence curve of the D100 baseline (docs/diagnosis.md): the default recipe
# (base_discrete.yaml: grounding pretraining + co-training, fine.method=baseline) trained for 10x
# today's updates (one pass over D100 is 926 updates of 32 frames), with a checkpoint kept at
# seven update counts (train.keep_steps). The diagnosis gives, at every kept checkpoint, the
# expert action's teacher-forced NLL on train and val_seen frames against the action marginal's
# (about 1.02 nats on the embedded default, computed from the data) and the closed-loop SR / OS
# on val_seen, so the update count is read off the curve instead of assumed.
#   finevln reproduce convergence train.progress=false        # resumable; ~10x one D100 run
# The points are checkpoints of ONE cosine schedule over 9,260 updates (a point's learning rate
# has not decayed as a run of that length would): confirm the chosen count with a run of it.
# baseline_5x_D100 / goal_code_5x_D100: the same at 5x (4,630 updates, checkpoints at 1x-5x), the
# plain instruction and the goal code side by side (results/convergence/ holds the measured curves).
# goal_code_D100: the goal-code control at the default update count (data.instruction=goal_code:
# "Go to the <goal landmark>." at training and test time instead of the instruction).
title: "Convergence of the D100 baseline and the goal-code control (val_seen, seed 0)"
seeds: [0]
eval_split: val_seen
eval_workers: 1
diagnose: {samples: 1000}
