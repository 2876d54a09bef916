# The paper's Table (design choices) at the 70% budget. Rows are built on the explicit-only,
# implicit-only or full configuration, as in the paper.
title: "Design choices at 70% (embedded benchmark, val_unseen)"
seeds: [0, 1, 2]
eval_split: val_unseen
eval_workers: 1          # runs go side by side (finevln reproduce in 2 terminals), one core each
claims:  # the paper's Table (design choices at 70%), R2R-CE val-unseen SR; baseline 38.5
  - {better: explicit_S10, worse: explicit_S2, paper: "S = 10 beats S = 2 (44.4 vs 40.0)"}
  - {better: explicit_S10, worse: explicit_S18, paper: "S = 10 beats S = 18 (44.4 vs 41.3)"}
  - {better: explicit_S10, worse: semantic_only, paper: "both targets beat semantic only (44.4 vs 42.0)"}
  - {better: explicit_S10, worse: geometric_only, paper: "both targets beat geometric only (44.4 vs 42.9)"}
  - {better: world_model, worse: cross_episode_only, paper: "world-model negatives help (42.5 vs 40.5)"}
  - {better: baseline, worse: placebo, paper: "the shuffled-future placebo falls below the baseline (34.9 vs 38.5)"}
  - {better: fine, worse: no_isolation_mask, paper: "removing the isolation mask hurts (45.3 vs 41.8)"}
  - {better: fine, worse: random_slot_init, paper: "random slot initialisation hurts (45.3 vs 42.3)"}
  - {better: fine, worse: no_detector, paper: "(not in the paper) l_t from the detector at every observation vs none"}
  - {better: fine, worse: bottleneck_32, paper: "(not in the paper; issue 17) full-width OAE / QPool vs a 32-wide bottleneck"}
  - {better: world_model_learned, worse: cross_episode_only, paper: "(issue 20) negatives from the learned world model help too"}
  - {better: world_model_learned, worse: world_model, paper: "(not in the paper; issue 20) the learned world model's negatives vs the simulator's"}
