# Design choices, 70%: the no-detector variant. Full FINE trained and tested without l_t: the
# learned "no box" token replaces the location cue on every training sample (box_dropout = 1.0)
# and at test time (location_token_at_inference = false), so training equals testing. The
# compiled paper keeps the detector's l_t at every observation (the default, row `full`).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: no_detector}
data: {budget: D70}
fine: {enabled: true, box_dropout: 1.0, location_token_at_inference: false}
