# Design choices, 70%: full FINE with random slot initialisation (no text or rank init)
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: random_slot_init}
data: {budget: D70}
fine: {method: fine, slot_init: random}
