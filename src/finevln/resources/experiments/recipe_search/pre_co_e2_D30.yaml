# As pre_co_e2_D100 on 30% of the demonstrations.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 30, method: pre_co_e2, recipe: "grounding pretraining + co-training (0.5 x QA, 32 questions a step)"}
data: {budget: D30}
fine: {method: baseline}
train: {epochs: 2}
