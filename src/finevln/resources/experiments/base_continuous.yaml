# The embedded default, continuous-trajectory policy (InternVLA-N1 DualVLN class): the same VLM
# with 4 latent queries and a flow-matching head over 8 future (dx, dy, dyaw) waypoints.
base: base_discrete.yaml
name: base_continuous
backbone:
  name: continuous
  continuous:
    num_queries: 4
    chunk: 8
    cond_dim: 128
    width: 128
    layers: 2
    heads: 4
    flow_steps: 5
