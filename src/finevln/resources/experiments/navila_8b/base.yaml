# NaVILA (Llama-3-8B + SigLIP-so400m/14-384 + mlp_downsample, a VILA checkpoint) as the backbone
# (docs/backbones_navila.md). For a GPU cluster, not run on this project's machines (no GPU, no
# weights here). Hyper-parameters: NaVILA's own fine-tuning recipe (scripts/train/sft_8frames.sh:
# lr 1e-4 for the LM, projector and vision tower, 1 epoch, cosine, warm-up 3%, weight decay 0,
# bf16, 8 frames = 7 history + current, 384 px -> a 27 x 27 patch grid -> 196 tokens per frame).
# Context: 8 x 196 = 1568 visual tokens + ~130 prompt / instruction tokens + the answer (~1.7k
# tokens), then FINE's S + 1 = 11.
#
#   torchrun --nproc_per_node 8 -m finevln train experiments/navila_8b/text_fine.yaml \
#       backbone.navila.model_dir=/models/navila-llama3-8b-8f data.root=/data/r2r/interndata
#
# Full fine-tuning, sharded with FSDP2 (each Llama decoder layer one unit): fp32 master weights,
# bf16 compute; the 8.13B trainable parameters (LM 8.03B, projector 35.7M, 4 SigLIP layers 61.0M;
# FINE adds 185M: its training modules and the head's readout) at 16 bytes each (weights,
# gradients, AdamW's two moments) = 130 GB (133 GB with FINE), 16.3 (16.6) GB per GPU on 8, plus
# the gathered root and layers and the activations (gradient checkpointing on in the LM; the 4
# tuned SigLIP layers over 8 frames are the largest part): ~54 GB per GPU at 20 samples each,
# computed, not measured (docs/backbones_navila.md, "Memory"). Only tested on CPU with tiny checkpoints. LoRA on DDP
# instead: train.strategy=ddp backbone.navila.dtype=bfloat16 backbone.navila.lora_rank=64
# (pip install 'finevln[lora]').
#
# Budgets: data.budget D30 / D70 / D100 (d30_*.yaml, d70_*.yaml; text_*.yaml = D100).
name: navila_8b_base
data:
  source: store
  root: data/r2r/interndata
  # the store of the NaVILA processor (its Llama-3 tokenizer's ids, its own frozen SigLIP features
  # at 27 x 27 x 1152 after 22 layers = mm_vision_select_layer -2 less the 4 tuned layers):
  #   finevln prepare --data data/r2r/interndata --out data/r2r/interndata/prepared_navila_8b
  #       --split train --split val_seen --processor navila --model-dir /models/navila-llama3-8b-8f
  #       --set navila.tuned_vision_layers=4 --set targets.grid_hw=[27,27] --set navila.device=cuda
  #       --world-model none
  store: data/r2r/interndata/prepared_navila_8b
  split: train
  val_split: val_seen
  budget: D100
backbone:
  name: navila
  vlm:
    history_frames: 7       # NaVILA's 8 video frames: 7 history + the current one
    max_instruction_tokens: 128
  navila:
    model_dir: ""           # set on the command line: a local NaVILA checkpoint folder (VILA layout)
    expect_hidden_size: 4096
    attn_implementation: sdpa   # FINE's 4-D mask; flash_attention_2 is refused with FINE
    dtype: float32          # FSDP's fp32 master weights (bf16 compute via train.precision); bfloat16 with DDP + LoRA
    gradient_checkpointing: true
    # NaVILA tunes its whole tower; here f_enc (FINE's semantic targets and the stored frame
    # features) is frozen, so the top 4 of the 26 layers it reads train (the "vision" group)
    tuned_vision_layers: 4
    max_answer_tokens: 16
    unparsable: forward     # NaVILA's fallback: one forward step
  fine_readout_heads: 32
fine:
  method: fine
  num_slots: 10
  # OAE and QPool at a bottleneck width of 512 inside H = 4096, as the Qwen2.5-VL-7B configs
  # (the paper gives neither module's width); SGAD (training only) at width 1024, depth 2.
  # FINE's inference share of the model: benchmarks/inference_overhead.py (the NaVILA row).
  oae_width: 512
  qpool_width: 512
  oae_heads: 8
  qpool_heads: 8
  sgad_width: 1024
  sgad_depth: 2
  sgad_heads: 16
train:
  strategy: fsdp            # shard over the ranks (each decoder layer one unit); sharded checkpoints
  epochs: 1
  batch_size: 160           # global: NaVILA's 10 per GPU x 2 accumulation on 8 GPUs, as one batch of 20 per GPU
  lr_lm: 1.0e-4
  lr_vision: 1.0e-4         # the tuned SigLIP layers
  lr_projector: 1.0e-4      # mm_projector
  lr_fine: 1.0e-4
  weight_decay: 0.0
  warmup_steps: 100         # ~3% of the steps of a D100 epoch (NaVILA: warmup_ratio 0.03)
  precision: bf16
  device: cuda
  grad_clip: 1.0
  log_every: 10
  ckpt_every: 500
