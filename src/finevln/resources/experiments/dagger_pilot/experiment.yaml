# DAgger pilot (issue: an embedded baseline that navigates): VLN-CE's DAgger with the simulator's
# expert at conservative settings, D100, seed 0, evaluated on val_seen only (the recipe is chosen
# there, never on val_unseen). Each row: round 0 on the demonstrations, then 3 rounds of rollouts
# through the same 720 training episodes (beta = 0.75 ** i, sampled learner actions, every visited
# frame labelled by the expert), each round trained for as many updates as round 0 took, from the
# previous round's weights and optimiser state (docs/dagger.md).
#   finevln reproduce dagger_pilot --jobs 2 train.progress=false          # resumable
#   finevln reproduce dagger_pilot --rows discrete_100_baseline           # one row
title: "DAgger pilot: baseline and FINE with 3 DAgger rounds (embedded benchmark, val_seen, seed 0)"
seeds: [0]
eval_split: val_seen
eval_workers: 1
diagnose: {samples: 1000, probe: true}
