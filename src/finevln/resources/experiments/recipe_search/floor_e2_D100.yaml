# As floor_D100, two passes over the budget.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: floor_e2, recipe: "no pretraining (the previous default)"}
data: {budget: D100}
fine: {method: baseline}
grounding: {pretrain: false, cotrain_weight: 0.0}
train: {epochs: 2}
