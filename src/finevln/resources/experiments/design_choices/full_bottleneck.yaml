# Design choices, 70%: full FINE with OAE and QPool run at a bottleneck width of 32
# inside the backbone's H = 128 (input / output projections, the residual stream at H), the
# embedded analogue of fine.oae_width = fine.qpool_width = 512 at Qwen2.5-VL-7B's H = 3584
# (FINE's inference share 4.0% -> 0.55%, benchmarks/inference_overhead.py). Against `full`.
base: ../base_discrete.yaml
row: {policy: discrete, budget: 70, method: bottleneck_32}
data: {budget: D70}
fine: {method: fine, oae_width: 32, qpool_width: 32}
