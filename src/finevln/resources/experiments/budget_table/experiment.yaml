# The paper's Table (data-efficient adaptation): budgets 100/70/30 x baseline/FINE x
# discrete (NaVILA class) and continuous (InternVLA-N1 DualVLN class) policies.
title: "Demonstration budgets: baseline vs FINE (embedded benchmark, val_unseen)"
seeds: [0, 1, 2]
eval_split: val_unseen
eval_workers: 1          # runs go side by side (finevln reproduce in 2 terminals), one core each
