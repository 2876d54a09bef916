# The discrete policy on the single-room variant of the embedded benchmark
# (`finevln generate --preset one_room`, or `finevln reproduce --prepare --preset one_room
# --data data/one_room`): one room, 3-5 named landmarks, one-landmark instructions. Same model
# and optimiser as base_discrete.yaml, two passes over the budget (D100: 720 episodes, 15.8k
# frames, 988 updates), because on this variant the full-data policy learns to read the
# instruction within two epochs (results/superseded/budget_table_one_room).
base: base_discrete.yaml
name: base_discrete_one_room
data:
  root: data/one_room
train:
  epochs: 2
grounding:
  # this variant's committed runs (results/superseded/budget_table_one_room, results/pilot_faithful_fine)
  # start from random weights: its baseline reads one-landmark instructions without pretraining
  pretrain: false
  cotrain_weight: 0.0
