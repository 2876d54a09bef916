# Grounding pretraining + co-training (base_discrete.yaml's own grounding: section, the recipe the search chose).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: pre_co, recipe: "grounding pretraining + co-training (0.5 x QA, 32 questions a step)"}
data: {budget: D100}
fine: {method: baseline}
