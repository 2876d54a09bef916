# The budget table (100/70/30 x baseline/FINE) for the discrete policy on the single-room
# variant, where 30% is data-starved: on the default houses no policy of this size reads its
# instruction at any budget (results/superseded/budget_table/diagnosis.md), so the default table cannot
# show a budget effect.
title: "Demonstration budgets, single-room variant: baseline vs FINE (discrete policy, val_unseen)"
seeds: [0, 1, 2]
eval_split: val_unseen
eval_workers: 1          # runs go side by side (finevln reproduce --jobs 2), one core each
