# Design choices, 70%: implicit only, + world-model (simulator) counterfactual negatives in phase 2
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: world_model}
data: {budget: D70}
fine: {method: fine, explicit: false, world_model_negatives: true}
