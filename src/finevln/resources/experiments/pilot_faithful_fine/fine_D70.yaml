# FINE at D70, single-room variant; lambda 0.07 (the code's default when the pilot ran).
base: ../base_discrete_one_room.yaml
row: {policy: discrete, budget: 70, method: fine}
data: {budget: D70}
fine: {method: fine, temperature: 0.07}
