# Design choices, 70%: the no-detector variant. Full FINE trained and tested without l_t: the
# learned "no box" token replaces the location cue in training and at test time
# (fine.location_cue = none), so training equals testing. The compiled paper keeps the
# detector's l_t at every observation (the default, location_cue = detector, row `full`).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: no_detector}
data: {budget: D70}
fine: {method: fine, location_cue: none}
