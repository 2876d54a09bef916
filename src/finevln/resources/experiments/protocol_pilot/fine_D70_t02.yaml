# FINE at D70, lambda 0.2 (the value the pilot's rule chose).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: fine_t02}
data: {budget: D70}
fine: {method: fine, temperature: 0.2}
