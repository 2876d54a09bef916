"""``train.strategy=fsdp``: torch FSDP2 (``fully_shard``) over the torchrun ranks.

Units: each transformer decoder layer of the backbone's language model is one unit, found
generically as the modules of a transformers class whose name ends in ``DecoderLayer``
(``LlamaDecoderLayer`` / ``Qwen2DecoderLayer`` in the embedded backbones' ``backbone.vlm.lm.layers``,
``Qwen2_5_VLDecoderLayer`` in the Qwen2.5-VL backbones' ``backbone.lm.layers``); then the root,
the whole policy, holds the rest (embeddings, projector, merger, heads, FINE). Every rank runs
every unit at every step (a unit one rank skipped would stall the others' all-gather). A layer's
parameters are all-gathered just before it runs and freed after it, so a rank holds 1/N of the
weights, gradients and AdamW state plus one layer at a time.

Precision: on CUDA with bf16 (``train.precision=bf16``, or ``auto`` on a GPU with bf16) the
parameters are all-gathered in bf16 and the gradients reduce-scattered in fp32
(``MixedPrecisionPolicy``); the sharded master weights and the optimizer keep the parameters' own
dtype. On CPU everything is fp32. FSDP all-gathers one dtype per unit, so the trainable parameters
of each unit must share a dtype (``check_unit_dtypes``): keep the weights in float32
(``backbone.qwen.dtype=float32``) and let ``train.precision=bf16`` give bf16 compute.

Gradients are DTensors sharded over the ranks; ``torch.nn.utils.clip_grad_norm_`` reduces over
the shards, so the clipped norm is the global one (``plain``: a Replicate DTensor -> a tensor).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from finevln.core.config import ConfigError


def decoder_layers(policy: nn.Module) -> list[nn.Module]:
    """The language model's decoder layers, in order (the FSDP units below the root): the
    modules of a transformers class whose name ends in ``DecoderLayer`` (or ``BertLayer``, the
    layers of ``backbone.vlm.lm: minilm``). torch's own
    ``nn.TransformerDecoderLayer`` (SGAD, the flow head) stays in the root on purpose: SGAD runs
    only on a batch with valid slots, and a unit that one rank runs and another skips would
    leave the other rank's all-gather waiting."""
    return [m for m in policy.modules()
            if (type(m).__name__.endswith("DecoderLayer") or type(m).__name__ == "BertLayer")
            and type(m).__module__.startswith("transformers.")]


def check_unit_dtypes(policy: nn.Module, units: list[nn.Module]) -> None:
    """Refuse, before sharding, a unit whose trainable parameters mix dtypes (FSDP2 would stop
    at the first forward with an assertion)."""
    inside = {id(p) for u in units for p in u.parameters()}
    groups = [(f"decoder layer {i} ({type(u).__name__})", list(u.parameters())) for i, u in enumerate(units)]
    groups.append(("the policy outside the decoder layers", [p for p in policy.parameters() if id(p) not in inside]))
    for name, params in groups:
        dtypes = sorted({str(p.dtype).replace("torch.", "") for p in params if p.requires_grad})
        if len(dtypes) > 1:
            raise ConfigError(
                f"train.strategy=fsdp: the trainable parameters of {name} mix dtypes {dtypes}; FSDP gathers one "
                "dtype per unit. Keep the weights in float32 (backbone.qwen.dtype=float32) and set "
                "train.precision=bf16 for bf16 compute")


def shard_policy(policy: nn.Module, device: torch.device, world_size: int, bf16: bool) -> nn.Module:
    """``fully_shard`` every decoder layer, then the root; returns the (same, now sharded) policy.
    Call after ``.to(device)`` and any freezing, before building the optimizer (sharding replaces
    the parameters by sharded ones)."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    units = decoder_layers(policy)
    check_unit_dtypes(policy, units)
    mesh = init_device_mesh(device.type, (world_size,))
    kwargs = {"mesh": mesh}
    if bf16 and device.type == "cuda":
        kwargs["mp_policy"] = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    for layer in units:
        fully_shard(layer, **kwargs)
    fully_shard(policy, **kwargs)
    return policy


def plain(t: torch.Tensor) -> torch.Tensor:
    """A (replicated) DTensor as a local tensor; anything else unchanged."""
    from torch.distributed.tensor import DTensor

    return t.full_tensor() if isinstance(t, DTensor) else t


def global_norm(tensors: list[torch.Tensor | None]) -> float:
    """The L2 norm over every tensor (DTensor shards reduced across the ranks)."""
    present = [t for t in tensors if t is not None]
    if not present:
        return 0.0
    return float(plain(torch.nn.utils.get_total_norm(present)))


def rng_snapshot(device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The torch RNG state (CPU, and the device's on CUDA) before a step's forward."""
    return torch.get_rng_state(), torch.cuda.get_rng_state(device) if device.type == "cuda" else None


def term_gradient_norms_by_forward(forward_terms: Callable[[], dict[str, torch.Tensor]], names: list[str],
                                   params: list[nn.Parameter], trainable: list[nn.Parameter],
                                   rng: tuple[torch.Tensor, torch.Tensor | None],
                                   device: torch.device) -> dict[str, float]:
    """Under FSDP: the gradient norm of each loss term with respect to ``params``, each from its
    own forward and backward pass. ``forward_terms()`` recomputes the step's weighted terms;
    it runs from the step's RNG state ``rng`` (``rng_snapshot`` before the step's forward) with
    the parameters not yet updated, so its terms are the step's. ``torch.autograd.grad`` cannot
    be used (the graph runs through the gathered copies of the parameters, not the sharded
    ones), nor several backward passes through one retained graph (FSDP's hooks then miss
    gradients). The step's gradients (``.grad`` of ``trainable``) are put aside and restored,
    and so is the RNG. The norms are those of the rank-averaged gradients; DDP's
    ``term_gradient_norms`` measures each rank's own and averages the norms (the same for one
    process)."""
    stash = [p.grad for p in trainable]
    out: dict[str, float] = {}
    try:
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            for name in names:
                for p in trainable:
                    p.grad = None
                torch.set_rng_state(rng[0])
                if rng[1] is not None:
                    torch.cuda.set_rng_state(rng[1], device)
                term = forward_terms()[name]
                if not term.requires_grad:
                    out[name] = 0.0
                    continue
                term.backward()
                out[name] = global_norm([p.grad for p in params])
    finally:
        for p, g in zip(trainable, stash):
            p.grad = g
    return out
