# The D100 baseline as it is (pre_co_D100 of recipe_search: the same run, shared), next to the
# goal-code control on the same val_seen episodes.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline, recipe: "grounding pretraining + co-training"}
data: {budget: D100}
fine: {method: baseline}
