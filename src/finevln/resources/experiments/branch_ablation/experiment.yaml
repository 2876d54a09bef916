# The paper's Table (contribution of the two branches) at 100% and 70%, with the two
# baselines of the method section: the plain backbone and the capacity-matched control
# (FINE tokens attached, w_e = w_i = 0, same steps).
title: "Branch ablation (embedded benchmark, val_unseen)"
seeds: [0, 1, 2]
eval_split: val_unseen
eval_workers: 1          # runs go side by side (finevln reproduce in 2 terminals), one core each
