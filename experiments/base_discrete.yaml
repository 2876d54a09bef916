# The embedded default, discrete-action policy (NaVILA class): baseline = fine.enabled=false,
# capacity-matched control = fine.aux_weights_zero=true, FINE = as written.
name: base_discrete
data:
  source: store            # the prepared store (finevln prepare); "demonstrations" builds targets in memory
  root: data/embedded
  split: train
  val_split: val_seen
  budget: D100             # D30 / D70 / D100 from data/embedded/budgets_train.json
backbone:
  name: discrete
  vlm:
    lm: llama
    hidden_size: 256
    num_layers: 4
    num_heads: 4
    text_embedding: minilm_frozen
    history_frames: 8
    history_tokens: 4
    projector: mlp2x
    attn_implementation: sdpa
  discrete:
    chunk_size: 1
    rebalance: inverse_sqrt_frequency
fine:
  enabled: true
  num_slots: 10
train:
  epochs: 2
  batch_size: 32
  lr_lm: 5.0e-4
  lr_fine: 5.0e-4
  warmup_steps: 50
  weight_decay: 0.01
  grad_clip: 1.0
  log_every: 10
  ckpt_every: 200
