"""What FINE costs at inference: latency of a backbone forward with the S + 1 FINE tokens vs
without (same backbone, same inputs, timed side by side in one run), and the parameters the
exported ``FineInference`` adds, as a count and as a share of

(a) a self-contained Llama of the embedded default's size (hidden 256, 4 layers, 4 heads,
    SwiGLU 704, MiniLM vocabulary, ~100 context tokens; random weights), and
(b) a Qwen2.5-VL-7B-sized transformers model built on the meta device (no weights):
    text hidden 3584, 28 layers, vocab 152064, plus its vision tower; FINE at H = 3584.

Paper figures (Sec. Real-World Evaluation Setup, Sec. Training and Inference): 5 ms overhead
over a 95.72 ms end-to-end step on an RTX 5090, about 143M parameters, about 1.7% of 8B.

Prints a Markdown table, then one JSON line. ``--qwen-latency`` also times the 7B-sized
language model with random bf16 weights (needs a CUDA GPU with ~32 GB free: the
weights are built in float32 on the GPU, then cast). ``--only sized`` runs (b)'s parameter
counts alone (seconds, no timing): FINE at H = 3584 for each mlp_ratio and bottleneck width
(``fine.oae_width`` / ``fine.qpool_width``) of ``SIZED``.

(b) and (c) use FINE as ``experiments/qwen2_5_vl_7b/dualvln_fine.yaml`` configures it (the
configs a GPU user runs: OAE / QPool at a bottleneck width of 512): ``rows[0]`` of
``qwen2_5_vl_7b_sized`` is that configuration, the other rows are the alternatives of ``SIZED``.

(d) NaVILA (Llama-3-8B + SigLIP-so400m + mlp_downsample, 8.49B, on the meta device): FINE's
inference share at H = 4096 as ``experiments/navila_8b/text_fine.yaml`` sets it, and ONE decoder
layer at Llama-3-8B width timed as (c) over NaVILA's context (8 frames x 196 tokens + text): that
timing (~45 s of CPU per pair) is not part of the default run, which stays within 3 minutes;
``--only navila`` runs (d) alone (3 pairs), ``--navila-layer-reps N`` adds it to the whole run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from finevln.fine import FineConfig, FineModule, isolation_mask

PAPER = {"overhead_ms": 5.0, "step_ms": 95.72, "fine_params": 143e6, "share_of_8b": 0.017,
         "sgad_params": 45.6e6}
EMBEDDED = dict(hidden=256, layers=4, heads=4, ffn=704, vocab=30522, text_dim=384, feature_dim=128,
                grid=(8, 8))
QWEN_TEXT = dict(hidden_size=3584, num_hidden_layers=28, intermediate_size=18944, num_attention_heads=28,
                 num_key_value_heads=4, vocab_size=152064, tie_word_embeddings=False)
QWEN_VISION = dict(depth=32, hidden_size=1280, intermediate_size=3420, out_hidden_size=3584, num_heads=16)
# (mlp_ratio, OAE / QPool bottleneck width; 0 = H) of the 7B-sized rows after the configured one
SIZED = [(4.0, 0), (2.0, 0), (1.0, 0), (4.0, 512), (4.0, 256), (1.0, 512), (1.0, 256)]
QWEN_FINE_CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "qwen2_5_vl_7b" / "dualvln_fine.yaml"
# NaVILA: Llama-3-8B + SigLIP-so400m/14-384 + mlp_downsample (1152 * 4 -> 4096 -> 4096)
NAVILA_TEXT = dict(hidden_size=4096, num_hidden_layers=32, intermediate_size=14336, num_attention_heads=32,
                   num_key_value_heads=8, vocab_size=128256, tie_word_embeddings=False)
NAVILA_VISION = dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                     image_size=384, patch_size=14)
NAVILA_FINE_CONFIG = Path(__file__).resolve().parents[1] / "experiments" / "navila_8b" / "text_fine.yaml"
# NaVILA's context at inference: 8 frames x 196 tokens (27 x 27 patches padded to 28 x 28, 2 x 2
# merged) + ~160 text tokens (the llama_3 template, the question, the "\n" after each frame, an R2R
# instruction of ~35 tokens, the assistant header)
NAVILA_CONTEXT = 8 * 196 + 160


def qwen_fine_config(path: Path = QWEN_FINE_CONFIG) -> FineConfig:
    """FINE's settings in the 7B experiment configs (``experiments/qwen2_5_vl_7b/``), or in ``path``."""
    from finevln.train.config import load_experiment

    return load_experiment(path).fine


def sized_variant(cfg: FineConfig, mlp_ratio: float, width: int, full_heads: int = 28) -> FineConfig:
    """``cfg`` at another mlp_ratio / OAE-QPool width (0 = H): ``full_heads`` heads at full width
    (the LM's: 28 for Qwen2.5-VL-7B), 8 at a bottleneck (28 does not divide 512; the head count
    does not change the parameter count)."""
    heads = 8 if width else full_heads
    return dataclasses.replace(cfg, mlp_ratio=mlp_ratio, oae_width=width, qpool_width=width,
                               oae_heads=heads, qpool_heads=heads)


def fine_inference(hidden: int, text_dim: int, feature_dim: int, grid, heads: int, device, dtype,
                   cfg: FineConfig | None = None, **cfg_kw):
    """FINE's exported inference module at ``hidden`` (``cfg``, or a FineConfig of ``heads`` and
    ``cfg_kw``), and the training module it came from."""
    torch.manual_seed(0)
    cfg = cfg or FineConfig(oae_heads=heads, qpool_heads=heads, **cfg_kw)
    module = FineModule(cfg, hidden, text_dim, feature_dim, feature_dim, 16, grid_hw=grid)
    return module.export_for_inference().to(device=device, dtype=dtype), module


def fine_inputs(cfg: FineConfig, batch, num_visual, grid, text_dim, feature_dim, hidden, device, dtype):
    g = torch.Generator().manual_seed(1)
    s = cfg.num_slots
    out = dict(
        landmark_text=torch.randn(batch, s, text_dim, generator=g),
        landmark_valid=torch.arange(s).unsqueeze(0).expand(batch, -1) < 3,  # M = 3 landmarks
        visual_tokens=torch.randn(batch, num_visual, hidden, generator=g),
        frozen_features=torch.randn(batch, grid[0] * grid[1], feature_dim, generator=g),
        # l_t: the detector's boxes at every observation (the compiled paper keeps the detector)
        current_boxes=torch.rand(batch, s, 2, 2, generator=g).sort(dim=2).values.reshape(batch, s, 4),
        current_boxes_valid=torch.arange(s).unsqueeze(0).expand(batch, -1) < 3,
    )
    return {k: v.to(device=device, dtype=dtype if v.is_floating_point() else v.dtype) for k, v in out.items()}


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def user_cpu_time() -> float:
    """The process's user CPU time: without the kernel's page-fault time for freshly mapped
    tensors, which a loaded machine varies by several per cent from call to call (tick
    resolution: for calls of seconds)."""
    return os.times().user


def clock_for(device, coarse_ok: bool = False) -> tuple[str, callable]:
    """(name, clock in seconds): on a CPU the process's CPU time, which other jobs on a busy
    machine do not inflate by descheduling this one (torch runs its kernels in this process's
    threads; ``coarse_ok``: user CPU time only, for calls of seconds); on a GPU wall time (its
    kernels run outside the process's CPU time)."""
    if torch.device(device).type == "cuda":
        return "wall", time.perf_counter
    if coarse_ok:
        return "process user CPU time", user_cpu_time
    return "process CPU time", time.process_time


def layer_flops(context: int, extra: int, hidden: int, kv_dim: int, ffn: int) -> float:
    """Multiply-adds x 2 of one decoder layer over ``context + extra`` tokens as the kernels run
    them: the projections and the SwiGLU MLP per token, and SDPA with an explicit mask, which
    computes the dense (L x L) scores and the weighted sum over every key."""
    n = context + extra
    per_token = 2 * (2 * hidden * hidden + 2 * hidden * kv_dim + 3 * hidden * ffn)
    return n * per_token + 4 * hidden * n * n


def pair_spread(ratios: list[float]) -> dict:
    """The median of per-pair ratios and its spread (quartiles, min, max)."""
    r = sorted(ratios)
    q = statistics.quantiles(r, n=4, method="inclusive") if len(r) > 1 else [r[0]] * 3
    return {"median": statistics.median(r), "p25": q[0], "p75": q[2], "min": r[0], "max": r[-1], "pairs": len(r)}


@torch.no_grad()
def time_side_by_side(lm, fine, inputs, context_len, reps, warmup, device, dtype, *, make_tokens_in_fine=True,
                      coarse_clock: bool = False) -> dict:
    """Median time of one LM forward without FINE and of make_tokens + mask + LM forward with
    FINE (``make_tokens_in_fine=False``: the FINE tokens made once before, so the FINE call is
    the mask + the forward over Lc + n tokens), interleaved in pairs (alternating order) so
    drift hits both equally, with the per-pair ratios; on ``clock_for(device)``."""
    hidden = inputs["visual_tokens"].shape[-1]
    batch = inputs["visual_tokens"].shape[0]
    context = torch.randn(batch, context_len, hidden, generator=torch.Generator().manual_seed(2)).to(device, dtype)
    pad = torch.ones(batch, context_len, dtype=torch.bool, device=device)

    def plain():
        mask = isolation_mask(pad, 0, 0, causal=True, dtype=dtype)  # the same 4-D mask path
        return lm(inputs_embeds=context, attention_mask=mask, use_cache=False).last_hidden_state

    made = None if make_tokens_in_fine else fine.make_tokens(**inputs)

    def with_fine():
        tokens = fine.make_tokens(**inputs) if made is None else made
        mask = fine.extend_attention_mask(pad, causal=True, dtype=dtype)
        return lm(inputs_embeds=torch.cat([context, tokens], 1), attention_mask=mask,
                  use_cache=False).last_hidden_state

    clock_name, clock = clock_for(device, coarse_clock)

    def once(fn) -> float:
        _sync(device)
        t0 = clock()
        fn()
        _sync(device)
        return (clock() - t0) * 1e3

    def tokens_only():  # the FINE initialisers alone (OAE + QPool + mask)
        fine.make_tokens(**inputs)
        fine.extend_attention_mask(pad, causal=True, dtype=dtype)

    for _ in range(warmup):
        once(plain), once(with_fine), once(tokens_only)
    base, fine_t, tok_t = [], [], []
    for r in range(reps):
        for fn, sink in ((plain, base), (with_fine, fine_t))[:: 1 if r % 2 == 0 else -1]:
            sink.append(once(fn))
        tok_t.append(once(tokens_only))
    b, f = statistics.median(base), statistics.median(fine_t)
    ratios = sorted(y / x for x, y in zip(base, fine_t))
    return {"base_ms": b, "fine_ms": f, "overhead_ms": f - b, "ratio": f / b,
            "make_tokens_ms": statistics.median(tok_t),
            "ratio_p10": ratios[len(ratios) // 10], "ratio_p90": ratios[(9 * len(ratios)) // 10],
            "pair_ratios": ratios, "base_times_ms": base, "fine_times_ms": fine_t, "clock": clock_name,
            "context_tokens": context_len, "fine_tokens": fine.num_tokens, "reps": reps}


def small_llama(device, dtype):
    import transformers

    torch.manual_seed(0)
    cfg = transformers.LlamaConfig(
        hidden_size=EMBEDDED["hidden"], num_hidden_layers=EMBEDDED["layers"],
        num_attention_heads=EMBEDDED["heads"], num_key_value_heads=EMBEDDED["heads"],
        intermediate_size=EMBEDDED["ffn"], vocab_size=EMBEDDED["vocab"], max_position_embeddings=1024,
        attn_implementation="sdpa")
    return transformers.LlamaModel(cfg).to(device=device, dtype=dtype).eval()


def random_batch(dims, batch: int, instruction_tokens: int = 32):
    """A NavBatch with the embedded default's shapes (inference needs no targets)."""
    from finevln.core.batch import NavBatch

    g = torch.Generator().manual_seed(0)
    B, S, Np, Th, C = batch, dims.num_slots, dims.num_patches, dims.history_frames, dims.chunk
    boxes = torch.rand(B, S, 2, 2, generator=g).sort(dim=2).values.reshape(B, S, 4)
    return NavBatch(
        instruction_ids=torch.randint(1000, 30000, (B, instruction_tokens), generator=g),
        instruction_mask=torch.ones(B, instruction_tokens, dtype=torch.bool),
        history_features=torch.randn(B, Th, Np, dims.feature_dim, generator=g),
        history_mask=torch.ones(B, Th, dtype=torch.bool),
        current_features=torch.randn(B, Np, dims.feature_dim, generator=g),
        landmark_text=torch.randn(B, S, dims.text_dim, generator=g),
        landmark_valid=torch.arange(S).expand(B, S) < 3,
        current_boxes=boxes, current_boxes_valid=torch.zeros(B, S, dtype=torch.bool),
        action=torch.zeros(B, dtype=torch.long), action_chunk=torch.zeros(B, C, dtype=torch.long),
        trajectory=torch.zeros(B, C, 3), trajectory_mask=torch.ones(B, C, dtype=torch.bool),
        stop=torch.zeros(B), episode_index=torch.arange(B), step_index=torch.zeros(B, dtype=torch.long))


def embedded_policy_overhead(reps: int, warmup: int, policy_name: str = "discrete") -> dict:
    """The real embedded default (experiments/base_<policy>.yaml): the whole inference step of
    the plain policy vs the same policy with FINE's exported inference module, same weights
    for everything they share, same inputs, interleaved."""
    from pathlib import Path

    from finevln.train.config import load_experiment
    from finevln.core.batch import DataDims
    from finevln.train.loop import make_policy

    base = Path(__file__).resolve().parents[1] / "experiments" / f"base_{policy_name}.yaml"
    out = {}
    policies = {}
    for enabled in (False, True):
        cfg = load_experiment(base, [f"fine.method={'fine' if enabled else 'baseline'}"])
        dims = DataDims(feature_dim=128, grid_hw=(8, 8), text_dim=384, semantic_dim=128, geometric_dim=16,
                        num_slots=cfg.fine.num_slots, history_frames=cfg.backbone.vlm.history_frames,
                        chunk=cfg.chunk, has_fine_targets=enabled)
        torch.manual_seed(0)
        pol = make_policy(cfg, dims).eval()
        if pol.fine is not None:
            pol.fine = pol.fine.export_for_inference()
        policies[enabled] = pol
    policies[True].backbone.load_state_dict(policies[False].backbone.state_dict(), strict=False)
    batch = random_batch(dims, 1)
    times = {False: [], True: []}
    with torch.no_grad():
        for i in range(warmup + reps):
            for enabled in (False, True):
                start = time.perf_counter()
                policies[enabled].act(batch)
                if i >= warmup:
                    times[enabled].append(time.perf_counter() - start)
    b, f = statistics.median(times[False]) * 1e3, statistics.median(times[True]) * 1e3
    n_base = count(policies[False])
    n_fine = count(policies[True]) - n_base
    out.update(policy=policy_name, base_ms=b, fine_ms=f, overhead_ms=f - b, ratio=f / b,
               backbone_params=n_base, fine_inference_params=n_fine, share=n_fine / n_base)
    return out


def count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def qwen_sized_counts(variants=SIZED) -> dict:
    """Parameter counts on the meta device: the Qwen2.5-VL-7B-sized model and FINE at H = 3584
    (text width = the VLM's own input embeddings, f_enc = the merged vision features). Row 0 is
    FINE as the 7B experiment configs set it (``config`` names the file); then one row per
    (mlp_ratio, bottleneck width) of ``variants`` other than that one, at the configured SGAD."""
    import transformers

    cfg = transformers.Qwen2_5_VLConfig(text_config=QWEN_TEXT, vision_config=QWEN_VISION,
                                        tie_word_embeddings=False)
    with torch.device("meta"):
        vlm = transformers.Qwen2_5_VLForConditionalGeneration(cfg)
    total, vision = count(vlm), count(vlm.model.visual)
    h = QWEN_TEXT["hidden_size"]
    configured = qwen_fine_config()
    fine_cfgs = [(configured, str(QWEN_FINE_CONFIG.relative_to(QWEN_FINE_CONFIG.parents[2])))]
    fine_cfgs += [(sized_variant(configured, ratio, width), None) for ratio, width in variants
                  if (ratio, width) != (configured.mlp_ratio, configured.oae_width)
                  or configured.oae_width != configured.qpool_width]
    rows = []
    for fine_cfg, source in fine_cfgs:
        with torch.device("meta"):
            fine = FineModule(fine_cfg, h, h, QWEN_VISION["out_hidden_size"], QWEN_VISION["out_hidden_size"], 2048,
                              grid_hw=(28, 37))  # a 518 x 392 frame at patch 14 (VGGT's grid)
        c = fine.count_parameters()
        rows.append({"mlp_ratio": fine_cfg.mlp_ratio, "width": fine_cfg.oae_width or h,
                     "qpool_width": fine_cfg.qpool_width or h, **c, "share": c["inference_total"] / total,
                     **({"config": source} if source else {})})
    return {"vlm_params": total, "vision_params": vision, "rows": rows}


def navila_sized_counts() -> dict:
    """Parameter counts on the meta device: NaVILA's model (Llama-3-8B, the whole SigLIP-so400m
    tower, the mlp_downsample projector) and FINE at H = 4096 as experiments/navila_8b/ sets it
    (text width = the LM's input embeddings, f_enc = the 27 x 27 grid of 1152-wide SigLIP features)."""
    import transformers

    from finevln.backbones.navila.projector import MlpDownsampleProjector

    h, v = NAVILA_TEXT["hidden_size"], NAVILA_VISION["hidden_size"]
    with torch.device("meta"):
        llm = transformers.LlamaForCausalLM(transformers.LlamaConfig(**NAVILA_TEXT))
        tower = transformers.SiglipVisionModel(transformers.SiglipVisionConfig(**NAVILA_VISION))
        projector = MlpDownsampleProjector(v, h)
        fine = FineModule(qwen_fine_config(NAVILA_FINE_CONFIG), h, h, v, v, 2048, grid_hw=(27, 27))
    total = count(llm) + count(tower) + count(projector)
    c = fine.count_parameters()
    return {"vlm_params": total, "llm_params": count(llm), "vision_params": count(tower), "projector_params": count(projector),
            "config": str(NAVILA_FINE_CONFIG.relative_to(NAVILA_FINE_CONFIG.parents[2])), **c,
            "oae_width": fine.cfg.oae_width or h,
            "share": c["inference_total"] / total}


@torch.no_grad()
def navila_layer_scaled(reps: int, warmup: int, context_len: int = NAVILA_CONTEXT, layers: int = 32,
                        token_reps: int = 5) -> dict:
    """ONE Llama-3-8B decoder layer (hidden 4096, 32 heads, 8 KV heads, MLP 14336) over NaVILA's
    context with and without FINE's tokens, FINE as experiments/navila_8b/ sets it at H = 4096 with
    V_t = 196 projected tokens and f_enc = 27 x 27 x 1152 (``layer_scaled``, as the Qwen row)."""
    import transformers

    cfg = transformers.LlamaConfig(**{**NAVILA_TEXT, "num_hidden_layers": 1, "vocab_size": 16}, attn_implementation="sdpa")
    return layer_scaled(transformers.LlamaModel, cfg, qwen_fine_config(NAVILA_FINE_CONFIG), (27, 27),
                        NAVILA_VISION["hidden_size"], 196, reps, warmup, context_len, layers, token_reps)


@torch.no_grad()
def qwen_latency(reps, warmup, context_len, text_cfg=QWEN_TEXT, device="cuda", dtype=torch.bfloat16) -> dict:
    """Side-by-side latency on a random-weight Qwen2 language model of ``text_cfg``'s size."""
    import transformers

    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--qwen-latency needs a CUDA GPU")
    with torch.device(device):
        lm = transformers.Qwen2Model(transformers.Qwen2Config(**text_cfg, attn_implementation="sdpa"))
    lm = lm.to(dtype).eval()
    h, grid = text_cfg["hidden_size"], (16, 16)
    heads = text_cfg["num_attention_heads"]
    fine, module = fine_inference(h, h, h, grid, heads, device, dtype)
    inputs = fine_inputs(module.cfg, 1, grid[0] * grid[1], grid, h, h, h, device, dtype)
    return time_side_by_side(lm, fine, inputs, context_len, reps, warmup, device, dtype)


# InternNav's context: 8 history + 1 current frame at 384 px (-> 392 px, 28 x 28 patches, 196 merged
# tokens + vision start/end = 198 tokens per frame) + ~110 prompt / instruction tokens + 4 latent queries.
QWEN_CONTEXT = 9 * 198 + 110 + 4


@torch.no_grad()
def make_tokens_ms(fine, inputs, reps: int, dtype=torch.float32, warmup: int = 1) -> float:
    """Median time of FINE's token initialisers alone (make_tokens + mask), on the CPU clock."""
    pad = torch.ones(1, 8, dtype=torch.bool)
    _, clock = clock_for("cpu")
    times = []
    for r in range(warmup + reps):
        t0 = clock()
        fine.make_tokens(**inputs)
        fine.extend_attention_mask(pad, causal=True, dtype=dtype)
        if r >= warmup:
            times.append((clock() - t0) * 1e3)
    return statistics.median(times)


@torch.no_grad()
def qwen_layer_scaled(reps: int, warmup: int, context_len: int = QWEN_CONTEXT, layers: int = 28,
                      token_reps: int = 5) -> dict:
    """ONE Qwen2.5-VL-7B decoder layer (hidden 3584, 28 heads, 4 KV heads, MLP 18944; random
    float32 weights, CPU) over the context with and without FINE's S + 1 tokens, plus FINE's token
    initialisers (make_tokens + mask) at H = 3584 with V_t = 196 merged tokens and f_enc = the
    28 x 28 grid of 1280-wide vision features, FINE as the 7B experiment configs set it (OAE /
    QPool at width 512); the initialisers at full width are timed too (``layer_scaled``)."""
    import transformers

    cfg = transformers.Qwen2Config(**{**QWEN_TEXT, "num_hidden_layers": 1, "vocab_size": 16}, attn_implementation="sdpa")
    return layer_scaled(transformers.Qwen2Model, cfg, qwen_fine_config(), (28, 28), QWEN_VISION["hidden_size"], 196,
                        reps, warmup, context_len, layers, token_reps)


# glibc malloc for the layer timings' worker process: never mmap (a layer's 100+ MB activations would
# be mapped afresh and page-faulted in on every call, unevenly on a busy machine), never trim the heap
KEEP_FREED_MEMORY = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(2**40)}


def layer_dtype() -> torch.dtype:
    """bfloat16 where this CPU has native bf16 matrix products (oneDNN; the dtype the 7B / 8B
    models run in, and 2-3x faster here than float32, so more pairs fit the time), else float32."""
    try:
        return torch.bfloat16 if torch.ops.mkldnn._is_mkldnn_bf16_supported() else torch.float32
    except (AttributeError, RuntimeError):
        return torch.float32


def layer_in_worker(which: str, reps: int, warmup: int, context_len: int, threads: int) -> dict:
    """``qwen_layer_scaled`` (``which="qwen"``) or ``navila_layer_scaled`` in a fresh process whose
    allocator keeps freed memory (``KEEP_FREED_MEMORY``), so neither side of a pair pays for page
    faults the other did not."""
    import subprocess

    import finevln

    src = str(Path(finevln.__file__).resolve().parents[1])
    env = {**os.environ, **KEEP_FREED_MEMORY, "OMP_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p)}
    spec = json.dumps([which, reps, warmup, context_len])
    out = subprocess.run([sys.executable, __file__, "--threads", str(threads), "--layer-worker", spec], env=env,
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


@torch.no_grad()
def layer_scaled(model_cls, cfg, configured: FineConfig, grid, fdim: int, num_visual: int, reps: int, warmup: int,
                 context_len: int, layers: int, token_reps: int = 5) -> dict:
    """ONE decoder layer of ``model_cls(cfg)`` (random weights in ``layer_dtype()``, CPU) over the context with
    and without FINE's S + 1 tokens, plus FINE's token initialisers (make_tokens + mask) at
    H = cfg.hidden_size with V_t = ``num_visual`` projected tokens and f_enc = the ``grid`` of
    ``fdim``-wide features, FINE as ``configured``; the initialisers at full width are timed too.
    The L-layer estimate per pair i of interleaved layer calls (plain, then with the tokens; the
    order alternates): ratio_i = (L * t_layer_i(Lc + S + 1) + t_tokens) / (L * t_layer_i(Lc));
    ``latency_ratio`` is their median (``latency_ratio_spread``: quartiles, min, max), after
    ``warmup`` untimed pairs. Both sides build the same explicit additive mask (the plain one with
    no FINE tokens), so both run the same SDPA kernel (flash attention on CPU). On the process's
    user CPU clock, so a busy machine's other jobs do not enter by descheduling it (they still share
    its caches: that is the spread); t_tokens is the median of ``token_reps`` calls. ``main`` runs
    it in a worker process that keeps freed memory (``layer_in_worker``)."""
    torch.manual_seed(0)
    dtype = layer_dtype()
    lm = model_cls(cfg).eval().to(dtype)
    h = cfg.hidden_size
    fine, module = fine_inference(h, h, fdim, grid, 0, "cpu", dtype, cfg=configured)
    inputs = fine_inputs(module.cfg, 1, num_visual, grid, h, fdim, h, "cpu", dtype)
    lm(inputs_embeds=torch.randn(1, 64, h, dtype=dtype), use_cache=False)  # first-call allocations, at a cheap length
    t = time_side_by_side(lm, fine, inputs, context_len, reps, warmup, "cpu", dtype, make_tokens_in_fine=False,
                          coarse_clock=True)
    tokens = make_tokens_ms(fine, inputs, token_reps, dtype)
    full, full_module = fine_inference(h, h, fdim, grid, 0, "cpu", dtype,
                                       cfg=sized_variant(configured, configured.mlp_ratio, 0, cfg.num_attention_heads))
    full_tokens = make_tokens_ms(full, inputs, token_reps, dtype)

    def per_pair(tok_ms: float) -> dict:
        return pair_spread([(layers * f + tok_ms) / (layers * b) for b, f in zip(t["base_times_ms"], t["fine_times_ms"])])

    spread, spread_full = per_pair(tokens), per_pair(full_tokens)
    # pair r ran the plain layer first when r is even: a position effect (the second call of a
    # pair slower, say) multiplies one order's ratios and divides the other's, so the geometric
    # mean of the two orders' medians cancels it
    ratios = [(layers * f + tokens) / (layers * b) for b, f in zip(t["base_times_ms"], t["fine_times_ms"])]
    by_order = [ratios[0::2], ratios[1::2]]
    balanced = (statistics.median(by_order[0]) * statistics.median(by_order[1])) ** 0.5 if by_order[1] else None
    kv_dim = h // cfg.num_attention_heads * cfg.num_key_value_heads
    flops = [layer_flops(context_len, extra, h, kv_dim, cfg.intermediate_size) for extra in (0, t["fine_tokens"])]
    # the FLOP-equivalent: the layer with the tokens costs the plain layer's time scaled by its
    # FLOPs, so only t_tokens / (L t_layer) is timed (a ~1e-4 term): stable on a busy CPU
    flop_ratio = flops[1] / flops[0] + tokens / (layers * t["base_ms"])
    return {"context_tokens": context_len, "fine_tokens": t["fine_tokens"], "layers": layers, "reps": reps,
            "warmup_pairs": warmup, "dtype": str(dtype).removeprefix("torch."),
            "oae_width": configured.oae_width or h, "qpool_width": configured.qpool_width or h,
            "layer_ms": t["base_ms"], "layer_with_fine_ms": t["fine_ms"], "make_tokens_ms": tokens,
            "latency_ratio": spread["median"], "latency_ratio_spread": spread,
            "latency_ratio_order_balanced": balanced,
            "pairs": [{"plain_ms": b, "fine_ms": f, "plain_first": r % 2 == 0}
                      for r, (b, f) in enumerate(zip(t["base_times_ms"], t["fine_times_ms"]))],
            "make_tokens_full_width_ms": full_tokens,
            "latency_ratio_full_width": spread_full["median"], "latency_ratio_full_width_spread": spread_full,
            "clock": t["clock"], "latency_ratio_flop_equivalent": flop_ratio,
            "flop_equivalent_formula": "F(Lc + S + 1) / F(Lc) + t_make_tokens / (L * t_layer(Lc)), F = layer_flops",
            "formula": f"median over interleaved pairs of (L * t_layer(Lc + S + 1) + t_make_tokens) / (L * t_layer(Lc)), "
                       f"L = {layers}",
            "fine_inference_params": module.count_parameters()["inference_total"],
            "fine_inference_params_full_width": full_module.count_parameters()["inference_total"]}


def print_sized(big: dict) -> None:
    print("| H = 3584, mlp_ratio | OAE / QPool width | slots + OAE | QPool | inference total | share | SGAD | "
          "P_imp + target proj |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for row in big["rows"]:
        mark = f" ({row['config']})" if row.get("config") else ""
        print(f"| {row['mlp_ratio']:g} | {row['width']}{mark} | {row['slots_oae'] / 1e6:.1f}M | {row['qpool'] / 1e6:.1f}M | "
              f"{row['inference_total'] / 1e6:.1f}M | {100 * row['share']:.2f}% | {row['sgad'] / 1e6:.1f}M | "
              f"{row['p_imp'] / 1e6:.1f}M |")
    print(f"\nThe Qwen2.5-VL-7B-sized model has {big['vlm_params'] / 1e9:.3f}B parameters "
          f"({big['vision_params'] / 1e6:.0f}M in the vision tower); share = FINE's inference parameters / "
          "that total. The paper gives no OAE / QPool width.\n")


def print_navila_rows(navila: dict, layer: dict | None) -> None:
    if layer is None:
        print("| (d) NaVILA: one Llama-3-8B decoder layer on CPU | not timed in the default run (to keep it within 3 "
              "minutes): --only navila, or --navila-layer-reps N | - |")
    else:
        print_layer_rows("(d) NaVILA: one Llama-3-8B decoder layer", layer)
    print(f"| (d) NaVILA: FINE inference params at H = 4096 ({navila['config']}: OAE / QPool width "
          f"{navila['oae_width']}) | {navila['inference_total'] / 1e6:.1f}M = {100 * navila['share']:.2f}% of "
          f"{navila['vlm_params'] / 1e9:.2f}B | {PAPER['fine_params'] / 1e6:.0f}M = {100 * PAPER['share_of_8b']:.1f}% of 8B |")


def print_layer_rows(what: str, layer: dict) -> None:
    """The table rows of one ``layer_scaled`` result."""
    tag = what.split(")")[0] + ")"
    print(f"| {what} on CPU ({layer['dtype']}), {layer['context_tokens']} context tokens: plain / + {layer['fine_tokens']} FINE tokens / "
          f"make_tokens | {layer['layer_ms']:.0f} / {layer['layer_with_fine_ms']:.0f} / {layer['make_tokens_ms']:.1f} ms | - |")
    sp = layer["latency_ratio_spread"]
    print(f"| {tag} {layer['layers']}-layer estimate {layer['formula']}, OAE / QPool width {layer['oae_width']} "
          f"({layer['clock']}) | x{layer['latency_ratio']:.4f} (min-max x{sp['min']:.4f}-x{sp['max']:.4f}, "
          f"{sp['pairs']} pairs) | x{PAPER['step_ms'] / (PAPER['step_ms'] - PAPER['overhead_ms']):.3f} |")
    if layer.get("latency_ratio_order_balanced"):
        print(f"| {tag} the same, geometric mean of the two call orders' medians | "
              f"x{layer['latency_ratio_order_balanced']:.4f} | - |")
    print(f"| {tag} FLOP-equivalent: {layer['flop_equivalent_formula']} | x{layer['latency_ratio_flop_equivalent']:.4f} | - |")
    print(f"| {tag} the same at full width (make_tokens {layer['make_tokens_full_width_ms']:.1f} ms) | "
          f"x{layer['latency_ratio_full_width']:.4f} | - |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--context", type=int, default=100, help="context tokens of the embedded-size backbone")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--qwen-latency", action="store_true")
    ap.add_argument("--qwen-context", type=int, default=1024)
    ap.add_argument("--layer-reps", type=int, default=6,
                    help="interleaved pairs of the 7B-width single-layer timing (CPU; ~5 s per bf16 layer call at the "
                         "default context, ~12 s in float32: more pairs narrow the spread)")
    ap.add_argument("--layer-warmup", type=int, default=1, help="untimed pairs before the timed ones (the first calls "
                    "at the full length grow the heap)")
    ap.add_argument("--layer-worker", help=argparse.SUPPRESS)
    ap.add_argument("--layer-context", type=int, default=QWEN_CONTEXT, help="context tokens of that layer timing")
    ap.add_argument("--navila-layer-context", type=int, default=NAVILA_CONTEXT,
                    help="context tokens of the Llama-3-8B-width single-layer timing (NaVILA's 8 frames + text)")
    ap.add_argument("--navila-layer-reps", type=int, default=None,
                    help="interleaved pairs of the Llama-3-8B-width single-layer timing (~15 s of CPU per layer call); "
                         "default 0 in the whole run (kept within 3 minutes), 3 with --only navila")
    ap.add_argument("--only", choices=["sized", "navila"],
                    help="run one section alone: 'sized' = (b)'s parameter counts, 'navila' = the NaVILA rows (d)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.layer_worker:  # a layer timing in a process of its own (layer_in_worker)
        which, reps, warmup, context_len = json.loads(args.layer_worker)
        fn = qwen_layer_scaled if which == "qwen" else navila_layer_scaled
        print(json.dumps(fn(reps, warmup, context_len)))
        return 0
    dtype = torch.float32
    if args.only == "sized":
        big = qwen_sized_counts()
        print("## FINE inference parameters at Qwen2.5-VL-7B size\n")
        print_sized(big)
        print(json.dumps({"benchmark": "inference_overhead", "only": "sized", "qwen2_5_vl_7b_sized": big, "paper": PAPER}))
        return 0

    navila_reps = args.navila_layer_reps if args.navila_layer_reps is not None else (3 if args.only == "navila" else 0)
    if args.only == "navila":
        navila = navila_sized_counts()
        navila_layer = layer_in_worker("navila", navila_reps, args.layer_warmup, args.navila_layer_context, args.threads)
        print("## FINE inference overhead at NaVILA size\n")
        print("| measure | this run | paper |")
        print("| --- | --- | --- |")
        print_navila_rows(navila, navila_layer)
        print(json.dumps({"benchmark": "inference_overhead", "only": "navila", "navila_8b_sized": navila,
                          "navila_8b_layer_scaled": navila_layer, "paper": PAPER}))
        return 0

    lm = small_llama(args.device, dtype)
    e = EMBEDDED
    fine, module = fine_inference(e["hidden"], e["text_dim"], e["feature_dim"], e["grid"], e["heads"],
                                  args.device, dtype)
    inputs = fine_inputs(module.cfg, 1, e["grid"][0] * e["grid"][1], e["grid"], e["text_dim"],
                         e["feature_dim"], e["hidden"], args.device, dtype)
    lat = time_side_by_side(lm, fine, inputs, args.context, args.reps, args.warmup, args.device, dtype)
    small_counts = module.count_parameters()
    small = {**lat, "backbone_params": count(lm), **{f"fine_{k}": v for k, v in small_counts.items()},
             "share": small_counts["inference_total"] / count(lm), "device": args.device, "threads": args.threads}
    real = [embedded_policy_overhead(max(10, args.reps // 4), args.warmup, name) for name in ("discrete", "continuous")]
    big = qwen_sized_counts()
    layer = layer_in_worker("qwen", args.layer_reps, args.layer_warmup, args.layer_context, args.threads)
    navila = navila_sized_counts()
    navila_layer = layer_in_worker("navila", navila_reps, args.layer_warmup, args.navila_layer_context,
                                   args.threads) if navila_reps > 0 else None
    if args.qwen_latency:
        big["latency"] = qwen_latency(args.reps, args.warmup, args.qwen_context)

    default = big["rows"][0]
    print("## FINE inference overhead\n")
    print("| measure | this run | paper |")
    print("| --- | --- | --- |")
    print(f"| (a) embedded-size Llama forward, {args.context} context tokens, no FINE | {lat['base_ms']:.2f} ms | "
          f"{PAPER['step_ms'] - PAPER['overhead_ms']:.2f} ms (8B, RTX 5090, end to end) |")
    print(f"| (a) same + {lat['fine_tokens']} FINE tokens (make_tokens + mask + forward) | {lat['fine_ms']:.2f} ms | "
          f"{PAPER['step_ms']:.2f} ms |")
    print(f"| (a) overhead | {lat['overhead_ms']:+.2f} ms, x{lat['ratio']:.3f} "
          f"(p10-p90 x{lat['ratio_p10']:.3f}-x{lat['ratio_p90']:.3f}) | +{PAPER['overhead_ms']:.0f} ms, "
          f"x{PAPER['step_ms'] / (PAPER['step_ms'] - PAPER['overhead_ms']):.3f} |")
    print(f"| (a) of which make_tokens + mask alone | {lat['make_tokens_ms']:.2f} ms | - |")
    print(f"| (a) FINE inference params / backbone | {small_counts['inference_total'] / 1e6:.2f}M / "
          f"{count(lm) / 1e6:.2f}M = {100 * small['share']:.1f}% | - |")
    for r in real:
        print(f"| (a) embedded default {r['policy']} policy, one inference step: plain / + FINE export | "
              f"{r['base_ms']:.2f} / {r['fine_ms']:.2f} ms (x{r['ratio']:.3f}, {r['overhead_ms']:+.2f} ms) | - |")
        print(f"| (a) embedded default {r['policy']} policy: FINE inference params / policy | "
              f"{r['fine_inference_params'] / 1e6:.2f}M / {r['backbone_params'] / 1e6:.2f}M = {100 * r['share']:.1f}% | - |")
    print(f"| (b) FINE inference params at H = 3584 ({default['config']}: mlp_ratio {default['mlp_ratio']:g}, "
          f"OAE / QPool width {default['width']}) | {default['inference_total'] / 1e6:.1f}M "
          f"= {100 * default['share']:.2f}% of {big['vlm_params'] / 1e9:.2f}B | "
          f"{PAPER['fine_params'] / 1e6:.0f}M = {100 * PAPER['share_of_8b']:.1f}% of 8B |")
    print(f"| (b) SGAD (width 1024, depth 2; training only) | {default['sgad'] / 1e6:.1f}M | "
          f"{PAPER['sgad_params'] / 1e6:.1f}M |")
    if "latency" in big:
        q = big["latency"]
        print(f"| (b) 7B-sized LM forward, {q['context_tokens']} tokens, bf16: no FINE / FINE | "
              f"{q['base_ms']:.2f} / {q['fine_ms']:.2f} ms (x{q['ratio']:.3f}) | 90.72 / 95.72 ms |")
    print_layer_rows("(c) one Qwen2.5-VL-7B decoder layer", layer)
    print_navila_rows(navila, navila_layer)
    print()
    print_sized(big)
    print(f"Latency (a) is measured on {args.device} with {args.threads} thread(s), batch 1, median of "
          f"{args.reps} interleaved runs.\n")
    print(json.dumps({"benchmark": "inference_overhead", "embedded": small, "embedded_policies": real, "qwen2_5_vl_7b_sized": big,
                      "qwen2_5_vl_7b_layer_scaled": layer, "navila_8b_sized": navila, "navila_8b_layer_scaled": navila_layer,
                      "paper": PAPER}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
