# Design choices, 70%: full FINE with the location token l_t replaced by the learned no-box token
# for half of the training samples (fine.box_dropout = 0.5), so that the policy also learns to act
# without the detector it loses at test time (the paper discards Grounding DINO at inference).
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: box_dropout_0.5}
data: {budget: D70}
fine: {enabled: true, box_dropout: 0.5}
