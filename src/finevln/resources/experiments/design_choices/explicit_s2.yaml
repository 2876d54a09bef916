# Design choices, 70%: explicit only, S = 2 slots
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: explicit_S2}
data: {budget: D70}
fine: {method: fine, implicit: false, num_slots: 2}
