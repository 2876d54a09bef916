# Habitat R2R-CE recipe (docs/habitat.md), discrete policy, FINE:
# trained on InternData-N1's R2R trajectories prepared with Grounding DINO boxes and VGGT
# geometry, evaluated with `finevln eval RUN --env habitat --task r2r`. Sizes are the embedded
# default's; not run on this project's machines (no GPU, no Habitat, no MP3D scenes here).
name: habitat_r2r_fine
data:
  source: store            # the prepared store (finevln prepare); "demonstrations" builds targets in memory
  root: data/r2r/interndata   # InternData-N1 R2R trajectories (<root>/<split>/<scene>/meta/...)
  split: train
  val_split: val_seen        # if your copy has no val_seen, set data.val_split to a split it has
  budget: D100             # D30 / D70 / D100 from data/embedded/budgets_train.json
backbone:
  name: discrete
  vlm:
    lm: llama
    hidden_size: 128        # sized for a 2-core CPU (throughput: benchmarks/train_throughput.py)
    num_layers: 3
    num_heads: 4
    text_embedding: minilm_frozen
    history_frames: 6
    history_tokens: 4
    projector: mlp2x
    attn_implementation: sdpa
  discrete:
    chunk_size: 1
    rebalance: inverse_sqrt_frequency
fine:
  method: fine
  num_slots: 10
  sgad_width: 64           # SGAD stays lightweight next to the backbone, as in the paper
  sgad_depth: 1
train:
  epochs: 1               # one pass over D100 = 720 episodes (~29.7k steps of demonstration)
  batch_size: 32
  lr_lm: 1.0e-3
  lr_fine: 1.0e-3
  warmup_steps: 50
  weight_decay: 0.01
  grad_clip: 1.0
  log_every: 10
  ckpt_every: 200
env:
  name: habitat            # finevln eval evaluates it in Habitat by default
