# Grounding pretraining and co-training on exist + where only (the first pilot's two types; every other
# type in the batch stops exist from being learnt, docs/grounding.md): its own pretraining and question bank.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: pre_co_ew, recipe: "as pre_co, pretraining and co-training on exist + where only (its own pretraining)"}
data: {budget: D100}
fine: {method: baseline}
grounding: {question_types: [exist, where]}
