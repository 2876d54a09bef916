# The paper's Table (design choices) at the 70% budget. Rows are built on the explicit-only,
# implicit-only or full configuration, as in the paper.
title: "Design choices at 70% (embedded benchmark, val_unseen)"
seeds: [0, 1, 2]
eval_split: val_unseen
eval_workers: 1          # runs go side by side (finevln reproduce in 2 terminals), one core each
