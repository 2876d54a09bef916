"""The optimiser and its schedule: AdamW over the policy's parameter groups (and the objectives'),
linear warm-up then cosine decay, the number of steps a run takes."""

from __future__ import annotations

import math

import torch

from finevln.backbones import FinePolicy
from finevln.core.config import ConfigError
from finevln.train.config import ExperimentConfig


def total_steps_for(cfg: ExperimentConfig, batches_per_epoch: int) -> int:
    if cfg.train.steps:
        return cfg.train.steps
    return max(1, math.ceil(cfg.train.epochs * batches_per_epoch))


def lr_factor(step: int, total: int, warmup: int, min_ratio: float) -> float:
    """Linear warm-up (capped at a tenth of training), then cosine decay to ``min_ratio``."""
    warmup = min(warmup, total // 10)
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def group_rates(policy: FinePolicy, cfg: ExperimentConfig) -> dict[str, float]:
    """The learning rate of each parameter group; freezes the groups at rate 0 (lr_vision = 0:
    no optimiser state, no gradients). Called before FSDP shards the policy, so the sharded
    parameters are born frozen."""
    t = cfg.train
    rates = {"lm": t.lr_lm, "head": t.lr_lm, "projector": t.lr_projector or t.lr_lm, "vision": t.lr_vision,
             "fine": t.lr_fine}
    named = policy.parameter_groups()
    if t.lr_vision > 0 and not named.get("vision"):
        raise ConfigError(f"train.lr_vision={t.lr_vision}: the {cfg.backbone.name} backbone has no trainable vision "
                          "encoder (the embedded policies read f_enc features computed once per frame; NaVILA's trains with "
                          "backbone.navila.tuned_vision_layers > 0); set it to 0")
    for name, params in named.items():
        if name not in rates:
            raise ConfigError(f"the backbone reports a parameter group {name!r}; known groups: {', '.join(rates)}")
        if rates[name] == 0:
            for p in params:
                p.requires_grad_(False)
    return rates


def build_optimizer(policy: FinePolicy, cfg: ExperimentConfig, device: torch.device,
                    extra: dict[str, tuple[float, list[torch.nn.Parameter]]] | None = None) -> torch.optim.Optimizer:
    """AdamW with separate learning rates for the language model and for FINE; weight decay on
    matrices only (biases, norms and single vectors are not decayed). ``extra``: more groups,
    name -> (lr, params), after the policy's (the grounding co-training's answer head)."""
    t = cfg.train
    rates = group_rates(policy, cfg)
    named = [(name, rates[name], params) for name, params in policy.parameter_groups().items()]
    named += [(name, lr, params) for name, (lr, params) in (extra or {}).items()]
    groups = []
    for name, lr, params in named:
        if lr == 0:  # frozen by group_rates
            continue
        decay = [p for p in params if p.ndim >= 2]
        no_decay = [p for p in params if p.ndim < 2]
        groups += [{"name": f"{name}", "params": decay, "lr": lr, "weight_decay": t.weight_decay},
                   {"name": f"{name}_no_decay", "params": no_decay, "lr": lr, "weight_decay": 0.0}]
    groups = [g for g in groups if g["params"]]
    # CUDA: the fused kernel. CPU: the multi-tensor (foreach) update, the same arithmetic as the
    # per-tensor loop bit for bit (tested) at a fraction of its Python overhead.
    kernel = {"fused": True} if device.type == "cuda" else {"foreach": True}
    return torch.optim.AdamW(groups, betas=tuple(t.betas), **kernel)
