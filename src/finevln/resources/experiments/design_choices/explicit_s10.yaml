# Design choices, 70%: explicit only, S = 10 slots (semantic + geometric targets)
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: explicit_S10}
data: {budget: D70}
fine: {method: fine, implicit: false, num_slots: 10}
