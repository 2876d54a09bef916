# Design choices, 70%: implicit only, shuffled-future placebo (targets from another episode)
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: placebo}
data: {budget: D70}
fine: {method: placebo, explicit: false}
