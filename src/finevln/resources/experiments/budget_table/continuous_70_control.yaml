# Budget table: continuous policy, 70% of the training demonstrations, capacity-matched control with l_t
# (FINE's S + 1 tokens and the location cue attached, w_e = w_i = 0, same steps): tells a FINE gain
# apart from the extra tokens and the detector box.
base: ../base_continuous.yaml
row: {policy: continuous, budget: 70, method: control}
data: {budget: D70}
fine: {method: control}
