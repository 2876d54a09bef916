# The plain baseline at D100: the recipe search's pre_co_D100.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 100, method: baseline}
data: {budget: D100}
fine: {method: baseline}
