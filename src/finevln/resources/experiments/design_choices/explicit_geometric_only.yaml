# Design choices, 70%: explicit only, geometric target only
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: geometric_only}
data: {budget: D70}
fine: {method: fine, implicit: false, semantic_target: false}
