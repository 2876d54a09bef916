# The protocol pilot (results/protocol_pilot/, issues 14 and 16): FINE against the plain baseline at
# D100 and D70 on the default houses and the recipe of the recipe search (base_discrete.yaml's
# grounding: section), and the InfoNCE temperature lambda at 0.07 and 0.2 at D70; seed 0, evaluated
# on val_seen ONLY, every run diagnosed (the rule fixed in advance reads the teacher-forced NLL).
#   finevln reproduce protocol_pilot --jobs 2 train.progress=false          # resumable
# base_D100 is the recipe search's pre_co_D100 (the same config, so the same run: reused when
# results/recipe_search/ has it).
title: "Protocol pilot: FINE vs baseline and lambda on the default houses (val_seen, seed 0)"
seeds: [0]
eval_split: val_seen
eval_workers: 1
diagnose: {samples: 1000}
