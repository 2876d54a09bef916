# Design choices, 70%: explicit only, S = 18 slots
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: explicit_S18}
data: {budget: D70}
fine: {method: fine, implicit: false, num_slots: 18}
