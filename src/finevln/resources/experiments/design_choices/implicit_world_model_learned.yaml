# Design choices, 70%: implicit only, + counterfactual negatives from the *learned* world model
# (no simulator) in phase 2, next to implicit_world_model (simulator) and implicit_cross_episode.
# Its store is made with a world model trained on D70's demonstrations only:
#   finevln train-world-model --data data/embedded --budget D70 --out data/embedded/world_model_D70
#   finevln prepare --data data/embedded --out data/embedded/prepared_learned_D70 \
#       --world-model learned --world-model-path data/embedded/world_model_D70
# (the landmark of each generated frame is re-detected by the vision tower's semantic classes).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: world_model_learned}
data: {budget: D70, store: data/embedded/prepared_learned_D70}
fine: {method: fine, explicit: false, world_model_negatives: true}
