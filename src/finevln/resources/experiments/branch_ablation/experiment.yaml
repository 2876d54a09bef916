# The paper's Table (contribution of the two branches) at 100% and 70%, with the two
# baselines of the method section: the plain backbone and the capacity-matched control
# (FINE tokens attached, w_e = w_i = 0, same steps).
title: "Branch ablation (embedded benchmark, val_unseen)"
seeds: [0, 1, 2]
eval_split: val_unseen
eval_workers: 1          # runs go side by side (finevln reproduce in 2 terminals), one core each
claims:  # the paper's Table (contribution of the two branches), R2R-CE val-unseen SR
  - {better: explicit, worse: baseline, paper: "explicit only helps (100%: 59.5 vs 58.2; 70%: 44.4 vs 38.5)"}
  - {better: implicit, worse: baseline, paper: "implicit only helps (100%: 59.6 vs 58.2; 70%: 42.5 vs 38.5)"}
  - {better: fine, worse: explicit, paper: "the full model beats explicit only (60.8 vs 59.5; 45.3 vs 44.4)"}
  - {better: fine, worse: implicit, paper: "the full model beats implicit only (60.8 vs 59.6; 45.3 vs 42.5)"}
  - {better: fine, worse: control, paper: "(not in the paper's table) FINE beats its capacity-matched control with l_t"}
