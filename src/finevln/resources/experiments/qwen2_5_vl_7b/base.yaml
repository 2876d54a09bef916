# Qwen2.5-VL-7B-Instruct as the backbone (docs/qwen2_5_vl.md). For a GPU cluster, not run on this
# project's machines (no GPU, no weights here). Hyper-parameters: the paper's compiled regime
# (LM lr 2e-4, vision 5e-6, two epochs, phase 1 = first half, bf16, 8 GPUs) and InternNav's
# (num_history 8, 384 px -> 392 px = a 28 x 28 patch grid = 196 merged tokens per frame,
# max_pixels 313600). Context: 8 history + 1 current frame = 9 x 198 = 1782 visual tokens plus
# ~110 prompt/instruction tokens and the head's tail (~1.9k tokens), then FINE's S + 1 = 11.
#
#   torchrun --nproc_per_node 8 -m finevln train experiments/qwen2_5_vl_7b/dualvln_fine.yaml \
#       backbone.qwen.model_dir=/models/Qwen2.5-VL-7B-Instruct data.root=/data/r2r/interndata
#
# Full fine-tuning, sharded with FSDP2 (train.strategy: fsdp below): fp32 master weights, bf16
# compute; parameters, gradients and AdamW state (16 bytes per trainable parameter, ~7.1-7.6B)
# split over the 8 ranks: ~15 GB each, plus activations and one gathered layer. Only tested on CPU with 2 gloo ranks and tiny
# models; not run on GPUs. LoRA on DDP instead: train.strategy=ddp backbone.qwen.dtype=bfloat16
# backbone.qwen.lora_rank=64 (pip install peft).
name: qwen2_5_vl_7b_base
data:
  source: store
  root: data/r2r/interndata
  # the store of the Qwen2.5-VL processor (its tokenizer's ids, its own f_enc at 28 x 28 x 1280):
  #   finevln prepare --data data/r2r/interndata --out data/r2r/interndata/prepared_qwen2_5_vl_7b
  #       --split train --split val_seen --processor qwen2_5_vl --model-dir /models/Qwen2.5-VL-7B-Instruct
  #       --set targets.grid_hw=[28,28] --set qwen.device=cuda --world-model none (docs/qwen2_5_vl.md)
  store: data/r2r/interndata/prepared_qwen2_5_vl_7b
  split: train
  val_split: val_seen
  budget: D100
backbone:
  name: qwen2_5_vl_dualvln
  vlm:
    history_frames: 8       # InternNav num_history
    max_instruction_tokens: 128
  qwen:
    model_dir: ""           # set on the command line: a local Qwen2.5-VL-7B-Instruct directory
    expect_hidden_size: 3584
    attn_implementation: sdpa   # FINE's 4-D mask; flash_attention_2 is refused with FINE
    dtype: float32          # FSDP's fp32 master weights (bf16 compute via train.precision); bfloat16 with DDP + LoRA
    gradient_checkpointing: true
    image_size: 384
    max_pixels: 313600
  continuous:               # InternVLA-N1 System 1: 4 latent queries, 3584 -> 768 projector, 32 waypoints
    num_queries: 4
    chunk: 32
    cond_dim: 768
    width: 384
    layers: 4
    heads: 8
    flow_steps: 10
  fine_readout_heads: 28
fine:
  method: fine
  num_slots: 10
  # OAE and QPool at a bottleneck width of 512 inside H = 3584 (input / output projections, the
  # residual stream at H; the paper gives neither module's width): FINE's inference parameters
  # 45.9M = 0.55% of the 8.29B model instead of 334M = 4.0% at full width (the paper: ~143M,
  # 1.7%; benchmarks/inference_overhead.py). On the embedded benchmark the analogue (32 inside
  # H = 128) is the design-choices row full_bottleneck (its figures: results/design_choices/ and
  # docs/qwen2_5_vl.md, "FINE's size in the 7B configs"). fine.oae_width=0 fine.qpool_width=0
  # restores full width (then oae_heads / qpool_heads must divide 3584, e.g. 28).
  oae_width: 512
  qpool_width: 512
  oae_heads: 8
  qpool_heads: 8
  # SGAD (training only) at width 1024, depth 2: 45.3M parameters, the paper's 45.6M.
  sgad_width: 1024
  sgad_depth: 2
  sgad_heads: 16
train:
  strategy: fsdp            # shard over the ranks (each decoder layer one unit); sharded checkpoints
  epochs: 2
  batch_size: 64            # global; 8 per GPU on 8 GPUs
  lr_lm: 2.0e-4
  lr_vision: 5.0e-6         # the merger (the vision blocks are the frozen f_enc)
  lr_fine: 2.0e-4
  warmup_steps: 200
  precision: bf16
  device: cuda
  grad_clip: 1.0
  log_every: 10
  ckpt_every: 1000
