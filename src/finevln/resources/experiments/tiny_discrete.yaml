# A tiny discrete-policy run on the synthetic task: for tests and smoke checks (seconds on a CPU).
name: tiny_discrete
data:
  source: synthetic
  synthetic: {num_episodes: 8, episode_length: 12, feature_dim: 16, grid: 4, instruction_tokens: 8,
              text_dim: 16, geometric_dim: 4, counterfactuals: 2}
backbone:
  name: discrete
  vlm: {hidden_size: 32, num_layers: 2, num_heads: 4, history_frames: 2, history_tokens: 1,
        text_embedding: learned, vocab_size: 2048, max_instruction_tokens: 16}
  discrete: {rebalance: none}
  continuous: {chunk: 4, width: 32, cond_dim: 32, heads: 4, layers: 1}
  fine_readout_heads: 4
fine:
  method: baseline
  num_slots: 2
  sgad_width: 32
  sgad_depth: 1
  contrastive_dim: 16
train:
  steps: 12
  batch_size: 8
  lr_lm: 3.0e-3
  lr_fine: 3.0e-3
  warmup_steps: 2
  log_every: 1
  ckpt_every: 4
  progress: false
