# Design choices, 70%: full FINE without the token-isolation mask
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: no_isolation_mask}
data: {budget: D70}
fine: {method: fine, isolation_mask: false}
