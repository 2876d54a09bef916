# The recipe search (results/recipe_search/, issue 15): the plain baseline on the default houses,
# seed 0, evaluated on val_seen ONLY (no val_unseen number is made here), every run diagnosed
# (instruction / view / history swap reliance, the linear grounding probe, the stop floor).
#   finevln reproduce recipe_search --jobs 2 train.progress=false          # resumable
#   finevln reproduce recipe_search --rows pre_co_ss2_D100,pre_co_ss2_fine_D100   # needs data/shared2
# The shared-start rows read data/shared2 (the same houses, val_seen and val_unseen as
# data/embedded, the training episodes in pairs):
#   python -c "from finevln.build import ensure_pipeline; ensure_pipeline('data/shared2', generate_overrides=['shared_start=2'], workers=1)"
#   (after generating, cp -al data/embedded/{vision_tower,grounding_bank,pretrained_vlm} data/shared2/ to reuse them)
title: "Recipe search: what makes the embedded baseline read its instruction (val_seen, seed 0)"
seeds: [0]
eval_split: val_seen
eval_workers: 1
diagnose: {samples: 1000, probe: true}
