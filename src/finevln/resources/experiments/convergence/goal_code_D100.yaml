# The goal-code control: the D100 baseline (pre_co_D100) reading "Go to the <goal landmark>."
# instead of its instruction, at training and test time. If this does not navigate either, the
# limit is navigation, not reading.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: goal_code, recipe: "grounding pretraining + co-training"}
data: {budget: D100, instruction: goal_code}
fine: {method: baseline}
