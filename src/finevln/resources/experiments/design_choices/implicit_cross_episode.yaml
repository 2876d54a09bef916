# Design choices, 70%: implicit only, cross-episode negatives only
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: cross_episode_only}
data: {budget: D70}
fine: {method: fine, explicit: false, world_model_negatives: false}
