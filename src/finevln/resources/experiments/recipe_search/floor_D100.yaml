# No grounding pretraining, no co-training (the library default before the search).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: floor, recipe: "no pretraining (the previous default)"}
data: {budget: D100}
fine: {method: baseline}
grounding: {pretrain: false, cotrain_weight: 0.0}
