# The faithful-FINE pilot (results/pilot_faithful_fine/, issue 14's check before any table): FINE (the
# faithful defaults: l_t from the detector at every observation, identity InfoNCE target, gradient
# balance, post-divergence negatives) against the plain baseline at D100 and D70, seed 0, on the
# single-room variant, evaluated on val_seen ONLY (no val_unseen number is made here).
#   finevln reproduce pilot_faithful_fine --prepare --preset one_room --data data/one_room --jobs 2 train.progress=false
#   finevln reproduce pilot_faithful_fine --rows baseline_D70,fine_D70 --jobs 2   # one pair only
title: "Faithful FINE vs baseline, single-room variant (val_seen, seed 0)"
seeds: [0]
eval_split: val_seen
eval_workers: 1
