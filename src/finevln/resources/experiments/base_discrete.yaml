# The embedded default, discrete-action policy (NaVILA class): baseline = fine.method=baseline,
# capacity-matched control = fine.method=control, FINE = as written.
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
  # lambda of Eq. (infonce): the paper gives no value; 0.2 against 0.07 was decided on val_seen by
  # the rule fixed in advance in results/protocol_pilot/ (the runs and figures are there)
  temperature: 0.2
grounding:
  # The paper's regime: the VLM is pretrained on grounding questions about views of the
  # training houses (never on demonstrations; the same for every budget, method and seed;
  # `finevln pretrain-vlm`, cached), and the questions stay as a co-training loss during navigation
  # (the same for baseline and FINE). The recipe of results/recipe_search/ under which the policy's
  # actions depend most on its instruction (val_seen; the figures are in that folder's README).
  pretrain: true
  cotrain_weight: 0.5
  cotrain_batch: 32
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
