# DAgger recipe search (issue: an embedded baseline that navigates): the DAgger settings the pilot
# (experiments/dagger_pilot, VLN-CE's beta = 0.75 ** i with sampled learner actions) did not try,
# chosen on val_seen only, D100, seed 0. A row here names the setting it changes; everything else
# is the pilot's discrete baseline (round 0 is the same run bit for bit).
#   finevln reproduce dagger_recipe --rows discrete_100_baseline_greedy_b0 train.progress=false   # resumable
title: "DAgger recipe search: rollout settings for the D100 baseline (embedded benchmark, val_seen, seed 0)"
seeds: [0]
eval_split: val_seen
eval_workers: 1
diagnose: {samples: 1000, probe: true}
