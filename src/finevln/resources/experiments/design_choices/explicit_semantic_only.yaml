# Design choices, 70%: explicit only, semantic target only
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: semantic_only}
data: {budget: D70}
fine: {method: fine, implicit: false, geometric_target: false}
