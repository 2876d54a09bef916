# As pre_co_D100, two passes over the budget.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: pre_co_e2, recipe: "grounding pretraining + co-training (0.5 x QA, 32 questions a step)"}
data: {budget: D100}
fine: {method: baseline}
train: {epochs: 2}
