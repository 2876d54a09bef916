"""The training loop: one flat function that reads top to bottom (nanoGPT style).

``train(cfg)`` runs in one process or under ``torchrun --nproc_per_node N``; each rank takes
``batch_size / N`` samples of every global batch (a ``DistributedSampler`` over one seeded
permutation per epoch), DDP averages the gradients, so N ranks follow the one-process run.
``train.strategy=fsdp`` shards parameters, gradients and optimizer state instead (``fsdp.py``);
the step is the same.
Resume is exact: model, optimizer, schedule, every RNG, and the data position (the sampler is
a pure function of seed, epoch and step) come back from the latest checkpoint.
"""

from __future__ import annotations

import contextlib
import math
import random
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from torch.utils.data import DistributedSampler

from finevln.backbones import FinePolicy, build_policy
from finevln.core.config import ConfigError, to_dict
from finevln.core.batch import NavBatch
from finevln.fine.module import training_only_parameters
from finevln.fine.schedule import LossWeights, loss_weights
from finevln.train.checkpoint import (META_FILE, git_sha, latest_checkpoint, load_model_weights, load_rank_state, load_sharded_state, rng_state,
                                     save_checkpoint, set_rng_state)
from finevln.train.config import ExperimentConfig, config_differences, with_absolute_paths
from finevln.core.batch import DataDims
from finevln.train.datasets.base import NavDataset, collate_samples
from finevln.train.distributed import DistInfo, any_rank, barrier, cleanup_distributed, mean_across_ranks, setup_distributed
from finevln.train.fsdp import plain, rng_snapshot, shard_policy, term_gradient_norms_by_forward
from finevln.train.logger import RunLogger
from finevln.core.io import atomic_write_json, read_json
from finevln.core.errors import FinevlnError


class NonFiniteLossError(FinevlnError, FloatingPointError):
    """A loss term became NaN or infinite; training stopped, the last good checkpoint is kept."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class BatchStream:
    """This rank's local batches, from global step ``start_step`` on, forever (epoch after epoch).

    Global batch k of epoch e is ``perm_e[k*G:(k+1)*G]``; rank r takes every N-th index of
    it (DistributedSampler's split), so the union over ranks is the one-process batch."""

    def __init__(self, dataset: NavDataset, global_batch: int, info: DistInfo, seed: int, start_step: int = 0):
        if global_batch % info.world_size:
            raise ConfigError(f"train.batch_size={global_batch} is not divisible by the {info.world_size} ranks")
        self.dataset = dataset
        self.local = global_batch // info.world_size
        self.sampler = DistributedSampler(dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                          seed=seed, drop_last=True)
        self.batches_per_epoch = len(self.sampler) // self.local
        if self.batches_per_epoch < 1:
            raise ConfigError(f"train.batch_size={global_batch} is larger than the {len(dataset)} training samples")
        self.epoch, self.skip = divmod(start_step, self.batches_per_epoch)

    def __iter__(self) -> Iterator[NavBatch]:
        while True:
            self.sampler.set_epoch(self.epoch)
            indices = list(self.sampler)
            for k in range(self.skip, self.batches_per_epoch):
                chunk = indices[k * self.local : (k + 1) * self.local]
                yield collate_of(self.dataset)([self.dataset[i] for i in chunk])
            self.epoch, self.skip = self.epoch + 1, 0


def collate_of(dataset: NavDataset):
    """A data source may bring its own collate (the prepared store's); else ``collate_samples``."""
    return getattr(dataset, "collate", collate_samples)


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
    rates = {"lm": t.lr_lm, "head": t.lr_head or t.lr_lm, "vision": t.lr_vision, "fine": t.lr_fine}
    named = policy.parameter_groups()
    if t.lr_vision > 0 and not named.get("vision"):
        raise ConfigError(f"train.lr_vision={t.lr_vision}: the {cfg.backbone.name} backbone has no trainable vision "
                          "encoder (the embedded policies read f_enc features computed once per frame); set it to 0")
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


def uses_bf16(cfg: ExperimentConfig, device: torch.device) -> bool:
    return cfg.train.precision == "bf16" or (
        cfg.train.precision == "auto" and device.type == "cuda" and torch.cuda.is_bf16_supported())


def autocast_for(cfg: ExperimentConfig, device: torch.device) -> contextlib.AbstractContextManager:
    if not uses_bf16(cfg, device):
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def check_dims(cfg: ExperimentConfig, dims: DataDims) -> None:
    if dims.history_frames != cfg.backbone.vlm.history_frames:
        raise ConfigError(f"data gives {dims.history_frames} history frames, backbone.vlm.history_frames="
                          f"{cfg.backbone.vlm.history_frames}")
    if dims.chunk < cfg.chunk:
        raise ConfigError(f"data gives chunks of {dims.chunk}, the {cfg.backbone.name} head needs {cfg.chunk}")
    if cfg.fine.enabled and dims.num_slots != cfg.fine.num_slots:
        raise ConfigError(f"data gives {dims.num_slots} landmark slots, fine.num_slots={cfg.fine.num_slots}")
    if cfg.fine.trains_aux and not dims.has_fine_targets:
        raise ConfigError("fine.enabled=true trains L_exp and L_imp, but the data source has no FINE targets")


def make_policy(cfg: ExperimentConfig, dims: DataDims) -> FinePolicy:
    return build_policy(cfg.backbone, cfg.fine, feature_dim=dims.feature_dim, grid_hw=dims.grid_hw,
                        text_dim=dims.text_dim, semantic_dim=dims.semantic_dim, geometric_dim=dims.geometric_dim)


def train_step(model: torch.nn.Module, batch: NavBatch, optimizer: torch.optim.Optimizer,
               scheduler: torch.optim.lr_scheduler.LRScheduler, weights: LossWeights, step: int,
               cfg: ExperimentConfig, info: DistInfo, autocast: Any, cotrain: "CoTraining | None" = None) -> dict[str, float]:
    model.train()
    policy = model.module if hasattr(model, "module") else model
    sharded = cfg.train.strategy == "fsdp"
    every = cfg.train.grad_norm_every
    measure = bool(every and policy.fine is not None and (step % every == 0) and (weights.w_e or weights.w_i))
    rng = rng_snapshot(info.device) if measure and sharded else None
    with autocast:
        out = model(batch, phase=weights.phase)
    qa_metrics: dict[str, float] = {}
    l_qa = None
    if cotrain is not None:  # grounding questions of the training houses (not demonstrations)
        with autocast:
            l_qa, qa_acc = cotrain.loss(policy, step, info)
        qa_metrics = {"L_qa": float(l_qa.detach()), "qa_acc": float(qa_acc)}
    terms = {"action": out.action_loss, "exp": out.aux["exp"], "imp": out.aux["imp"]}
    bad = [name for name, v in terms.items() if not torch.isfinite(v.detach()).all()]
    if any_rank(bool(bad), info):
        what = ", ".join(f"L_{n} = {float(terms[n].detach())}" for n in bad) or "a loss term on another rank"
        raise NonFiniteLossError(f"step {step + 1}: non-finite loss ({what}); stopped, the last good checkpoint is kept")
    # Eq. (total): L_total = w_a L_action + w_e L_exp + w_i L_imp
    weighted = weighted_terms(out, weights)
    loss = weighted["action"] + weighted["exp"] + weighted["imp"]
    if l_qa is not None:
        loss = loss + cotrain.weight * l_qa
    optimizer.zero_grad(set_to_none=True)
    balance: dict[str, float] = {}
    if measure and not sharded:
        balance = balance_aux_gradient(policy, weighted, cfg.fine.aux_grad_ratio, info)
    loss.backward()
    if cotrain is not None:
        cotrain.sync_head_gradients(info)
    if measure and sharded:  # one more forward and backward per term (fsdp.term_gradient_norms_by_forward)
        def forward_terms() -> dict[str, torch.Tensor]:
            with autocast:
                return weighted_terms(model(batch, phase=weights.phase), weights)

        trainable = [p for g in optimizer.param_groups for p in g["params"]]
        balance = balance_aux_gradient(policy, weighted, cfg.fine.aux_grad_ratio, info, measure=lambda shared: (
            term_gradient_norms_by_forward(forward_terms, list(weighted), shared, trainable, rng, info.device)))
    # with FSDP the gradients are DTensor shards: clip_grad_norm_ reduces over them (the global
    # norm) and returns a replicated DTensor, made a plain tensor here
    limit = cfg.train.grad_clip if cfg.train.grad_clip > 0 else float("inf")
    heads = {id(p) for p in training_only_parameters(policy.fine)} if policy.fine is not None else set()
    params = [p for g in optimizer.param_groups for p in g["params"]]
    if cfg.train.grad_clip_mode == "per_group" and heads:
        head_norm = plain(torch.nn.utils.clip_grad_norm_([p for p in params if id(p) in heads], limit))
        grad_norm = plain(torch.nn.utils.clip_grad_norm_([p for p in params if id(p) not in heads], limit))
        balance["grad_norm_heads"] = float(head_norm)
    else:
        grad_norm = plain(torch.nn.utils.clip_grad_norm_(params, limit))
    if any_rank(not bool(torch.isfinite(grad_norm)), info):
        raise NonFiniteLossError(f"step {step + 1}: non-finite gradient norm ({float(grad_norm)}); stopped, the last "
                                 "good checkpoint is kept")
    lrs = {f"lr_{g['name']}": g["lr"] for g in optimizer.param_groups if not g["name"].endswith("_no_decay")}
    optimizer.step()
    scheduler.step()
    metrics = {"loss": float(loss.detach()), "L_action": float(out.action_loss.detach()), "L_exp": float(out.aux["exp"].detach()),
               "L_imp": float(out.aux["imp"].detach()), "w_a": weights.w_a, "w_e": weights.w_e, "w_i": weights.w_i,
               "phase": weights.phase, "grad_norm": float(grad_norm), **lrs, **balance, **qa_metrics}
    metrics.update({k: float(v) for k, v in out.parts.items()})
    return metrics


def weighted_terms(out: Any, weights: LossWeights) -> dict[str, torch.Tensor]:
    return {"action": weights.w_a * out.action_loss, "exp": weights.w_e * out.aux["exp"],
            "imp": weights.w_i * out.aux["imp"]}


def term_gradient_norms(terms: dict[str, torch.Tensor], params: list[torch.nn.Parameter]) -> dict[str, float]:
    """The gradient norm of each loss term with respect to ``params``, without touching
    ``.grad`` (the step's own backward follows on the same graph)."""
    out = {}
    for name, term in terms.items():
        if not term.requires_grad:
            out[name] = 0.0
            continue
        grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
        out[name] = math.sqrt(sum(float((g.float() ** 2).sum()) for g in grads if g is not None))
    return out


def balance_aux_gradient(policy: FinePolicy, weighted: dict[str, torch.Tensor], ratio: float,
                         info: DistInfo, measure: Any = None) -> dict[str, float]:
    """Measure each weighted term's gradient norm into the shared backbone (gn_action, gn_exp,
    gn_imp, before any scaling) and, with ``ratio`` > 0, set FINE's aux gradient scale so that
    the auxiliary gradient into the backbone is at most ``ratio`` x the action's:
    s = min(1, ratio * gn_action / (gn_exp + gn_imp)). Averaged over ranks, so every rank
    scales alike; it holds until the next measurement. ``measure(shared)`` replaces the
    measurement (FSDP: ``fsdp.term_gradient_norms_by_forward``)."""
    shared = [p for p in policy.backbone.parameters() if p.requires_grad]
    scale = float(policy.fine.aux_grad_scale)
    norms = term_gradient_norms(weighted, shared) if measure is None else measure(shared)
    raw = {"gn_action": norms["action"], "gn_exp": norms["exp"] / max(scale, 1e-12),
           "gn_imp": norms["imp"] / max(scale, 1e-12)}
    raw = mean_across_ranks(raw, info)
    aux = raw["gn_exp"] + raw["gn_imp"]
    if ratio > 0 and aux > 0:
        policy.fine.aux_grad_scale.fill_(min(1.0, ratio * raw["gn_action"] / aux))
    return {**raw, "aux_grad_scale": float(policy.fine.aux_grad_scale)}


@torch.no_grad()
def evaluate(policy: FinePolicy, dataset: NavDataset, cfg: ExperimentConfig, device: torch.device,
             autocast: Any, phase: int) -> dict[str, float]:
    """Mean losses over the first ``eval_batches`` batches of ``dataset`` in a fixed order, under a
    forked RNG (the flow head draws noise), so evaluating never perturbs training."""
    policy.eval()
    sums: dict[str, float] = {}
    n_batches = 0
    local = cfg.train.batch_size
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(cfg.train.seed + 7919)
        for k in range(min(cfg.train.eval_batches, math.ceil(len(dataset) / local))):
            idx = range(k * local, min(len(dataset), (k + 1) * local))
            batch = collate_of(dataset)([dataset[i] for i in idx]).to(device)
            with autocast:
                out = policy(batch, phase=phase)
            values = {"L_action": out.action_loss, "L_exp": out.aux["exp"], "L_imp": out.aux["imp"], **out.parts}
            for key, v in values.items():
                sums[key] = sums.get(key, 0.0) + float(v)
            n_batches += 1
    policy.train()
    return {k: v / max(1, n_batches) for k, v in sums.items()}


class CoTraining:
    """The grounding questions as a co-training loss during navigation (``grounding.cotrain_weight``):
    each step, ``cotrain_batch`` questions of the training houses' bank, drawn as a pure function
    of (seed, step, rank) so a resumed run draws the same ones, answered by a training-only
    answer head over the head-query states. Identical for baseline and FINE; no demonstrations."""

    def __init__(self, bank: Any, head: torch.nn.Module, cfg: ExperimentConfig, device: torch.device) -> None:
        self.bank, self.head, self.device = bank, head.to(device), device
        self.weight = cfg.grounding.cotrain_weight
        self.batch_size = cfg.grounding.cotrain_batch
        self.history = cfg.backbone.vlm.history_frames
        self.seed = cfg.train.seed

    def loss(self, policy: FinePolicy, step: int, info: DistInfo) -> tuple[torch.Tensor, torch.Tensor]:
        from finevln.grounding.model import qa_loss

        gen = torch.Generator().manual_seed((self.seed * 1_000_003 + step) * 64 + info.rank)
        idx = torch.randint(len(self.bank), (self.batch_size,), generator=gen)
        return qa_loss(policy.backbone.vlm, self.head, self.bank.batch(idx, self.history, self.device))

    def sync_head_gradients(self, info: DistInfo) -> None:
        """The head is outside DDP: average its gradients over ranks by hand."""
        if not info.enabled:
            return
        import torch.distributed as dist

        for p in self.head.parameters():
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= info.world_size


def setup_grounding(policy: FinePolicy, cfg: ExperimentConfig, info: DistInfo, device: torch.device,
                    log: Any = print) -> tuple["CoTraining | None", dict[str, Any]]:
    """Start the backbone's VLM from the grounding-pretrained checkpoint (``grounding.pretrain``;
    built and cached on first use) and set up co-training (``grounding.cotrain_weight``)."""
    g = cfg.grounding
    if not g.used:
        return None, {}
    from finevln.grounding.model import AnswerHead
    from finevln.grounding.pretrain import _tower, ensure_bank, ensure_pretrained_vlm, identity, load_answer_head, load_pretrained

    tower, tower_hash = _tower(cfg.data.tower_dir())
    vlm = policy.backbone.vlm
    info_out: dict[str, Any] = {}
    path = None
    if g.pretrain:
        path = Path(g.checkpoint) if g.checkpoint else ensure_pretrained_vlm(
            cfg.data.root, cfg.data.tower_dir(), cfg.backbone, g, log=log, progress=cfg.train.progress and info.is_main)
        meta = load_pretrained(vlm, path, identity(cfg.backbone, vlm, tower_hash))
        info_out = {"pretrained_vlm": str(path), "held_out_accuracy": meta.get("held_out_accuracy", {})}
    if g.cotrain_weight <= 0:
        return None, info_out
    bank = ensure_bank(Path(cfg.data.root), "train", g, tower, tower_hash, cfg.backbone.vlm.max_instruction_tokens,
                       log=log, progress=cfg.train.progress and info.is_main)
    head = load_answer_head(path, vlm.hidden_size) if path is not None else AnswerHead(vlm.hidden_size)
    info_out["cotrain_questions"] = len(bank)
    return CoTraining(bank, head, cfg, device), info_out


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    checkpoint: Path | None
    last: dict[str, float]
    eval: dict[str, float]


def code_change(ckpt: Path) -> dict[str, str] | None:
    """``{checkpoint_git_sha, git_sha}`` when checkpoint ``ckpt`` was written at another commit
    than the code now running (a ``-dirty`` suffix counts as different); None when they agree or
    either is unknown. Resuming stays allowed (a fix may be exactly what the resume is for)."""
    meta = read_json(ckpt / META_FILE) if (ckpt / META_FILE).is_file() else {}
    then, now = str(meta.get("git_sha", "unknown")), git_sha()
    if "unknown" in (then, now) or then == now:  # (the same sha, both dirty: cannot tell, not reported)
        return None
    return {"checkpoint_git_sha": then, "git_sha": now}


def train(cfg: ExperimentConfig, *, resume: bool = True,
          datasets: tuple[NavDataset, NavDataset | None] | None = None, wait: bool = False) -> TrainResult:
    """Train ``cfg``; ``datasets`` overrides the configured data source (train, val).

    Each rank holds an exclusive lock on the run directory while it trains, so a second
    ``finevln train`` on the same run is refused (``LockedError`` naming the holder's pid) or,
    with ``wait``, waits for the first to finish and then resumes from its checkpoint."""

    from tqdm.auto import tqdm

    from finevln.core.locks import output_lock, rank_lock_name

    cfg = with_absolute_paths(cfg)  # the run folder's config works from any directory
    sharded = cfg.train.strategy == "fsdp"
    info = setup_distributed(cfg.train.device, group_for_one=sharded)
    device = info.device
    run_dir = cfg.run_dir()
    locks = contextlib.ExitStack()
    try:
        locks.enter_context(output_lock(run_dir, f"finevln train {cfg.name} (rank {info.rank})", wait=wait,
                                        name=rank_lock_name(info.rank), log=print))
        if datasets is None:
            from finevln.train.datasets import build_datasets

            datasets = build_datasets(cfg)
        train_set, val_set = datasets
        dims = train_set.dims
        check_dims(cfg, dims)
        cfg.fine.check_train_equals_test()

        seed_everything(cfg.train.seed)  # identical initial weights on every rank
        policy = make_policy(cfg, dims)
        policy.backbone.fit_to_data(train_set)  # class weights / waypoint statistics (buffers)
        cotrain, grounding_info = setup_grounding(policy, cfg, info, device)  # before .to(): loads CPU weights
        policy.to(device)
        if sharded:  # before the optimizer: sharding replaces the parameters by their shards
            group_rates(policy, cfg)
            shard_policy(policy, device, info.world_size, bf16=uses_bf16(cfg, device))
        extra = {"qa": (cfg.train.lr_lm, list(cotrain.head.parameters()))} if cotrain is not None else None
        optimizer = build_optimizer(policy, cfg, device, extra)
        stream = BatchStream(train_set, cfg.train.batch_size, info, cfg.train.seed)
        total_steps = total_steps_for(cfg, stream.batches_per_epoch)
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lr_factor(s, total_steps, cfg.train.warmup_steps, cfg.train.min_lr_ratio))
        logger = RunLogger(run_dir, enabled=info.is_main)

        start_step, code = 0, None
        ckpt = latest_checkpoint(run_dir) if resume else None
        if ckpt is not None:
            saved = read_json(ckpt / "config.json")
            diffs = config_differences(saved, cfg)
            if diffs:
                raise ConfigError(f"{ckpt}: checkpoint was trained with another config; refusing to resume. "
                                  "Differences: " + "; ".join(diffs[:10]) + ". Use another output_dir or --no-resume.")
            state = load_rank_state(ckpt, info.rank)
            if cotrain is not None:
                cotrain.head.load_state_dict(state["qa_head"])
            if sharded:
                load_sharded_state(ckpt, policy, optimizer)
            else:
                load_model_weights(policy, ckpt)
                optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            set_rng_state(state["rng"])
            start_step = int(state["step"])
            logger.truncate(start_step)
            if start_step < total_steps:  # the run key has no code version: say so, and record it in run.json
                code = code_change(ckpt)
                if code and info.is_main:
                    print(f"train: resuming {run_dir} at step {start_step} under other code than its checkpoint's "
                          f"(checkpoint {code['checkpoint_git_sha']}, now {code['git_sha']})", file=sys.stderr)
            elif (run_dir / "run.json").is_file():  # a finished run trains no more: keep what its resume said
                code = read_json(run_dir / "run.json").get("resumed_under_other_code")
        else:
            seed_everything(cfg.train.seed + 1000 * info.rank)  # per-rank seeds for noise / dropout
        if info.is_main:
            atomic_write_json(run_dir / "run.json", {
                "config": to_dict(cfg), "dims": to_dict(dims), "world_size": info.world_size,
                "total_steps": total_steps, "batches_per_epoch": stream.batches_per_epoch,
                "train_samples": len(train_set), "resumed_from": start_step, "grounding": grounding_info,
                **({"resumed_under_other_code": code} if code else {})})
        if policy.fine is not None and start_step < total_steps:
            policy.fine.fit_to_data(train_set)  # teacher statistics of Eq. (lexp) targets (buffers; not saved)
            if not sharded:  # FSDP placed every buffer on the device already
                policy.fine.to(device)
        stream = BatchStream(train_set, cfg.train.batch_size, info, cfg.train.seed, start_step)
        model: torch.nn.Module = policy  # under FSDP the policy itself is the sharded module
        if info.enabled and not sharded:
            model = torch.nn.parallel.DistributedDataParallel(
                policy, device_ids=[device.index] if device.type == "cuda" else None, broadcast_buffers=False)
        autocast = autocast_for(cfg, device)
        meta = {"dims": to_dict(dims), "total_steps": total_steps, "backbone": cfg.backbone.name,
                "fine_enabled": cfg.fine.enabled, "train_samples": len(train_set), "strategy": cfg.train.strategy,
                # the landmark parse the agent must repeat at inference (FINE keeps the parse)
                "landmark_parser": getattr(train_set, "landmark_parser", "gt")}
        if getattr(train_set, "frame_encoder", None):  # what made the frame features (the agent checks it)
            meta["frame_encoder"] = train_set.frame_encoder

        def checkpoint(step: int) -> Path:
            # FSDP: the optimizer goes into the sharded checkpoint with the model; the full
            # weights (what eval and export read) are gathered at the last step only
            rank_state = {"scheduler": scheduler.state_dict(), "rng": rng_state(), "step": step}
            if not sharded:
                rank_state["optimizer"] = optimizer.state_dict()
            if cotrain is not None:
                rank_state["qa_head"] = cotrain.head.state_dict()
            return save_checkpoint(run_dir, step, policy, cfg, rank_state=rank_state, rank=info.rank,
                                   world_size=info.world_size, meta=meta, keep=cfg.train.keep_checkpoints,
                                   barrier=lambda: barrier(info), sharded_optimizer=optimizer if sharded else None,
                                   full_weights=not sharded or step == total_steps)

        last: dict[str, float] = {}
        eval_metrics: dict[str, float] = {}
        path = ckpt
        bar = tqdm(total=total_steps, initial=start_step, disable=not (info.is_main and cfg.train.progress),
                   desc=cfg.name, dynamic_ncols=True)
        batches = iter(stream)
        window_start, window_samples = time.time(), 0
        for step in range(start_step, total_steps):
            batch = next(batches).to(device)
            weights = loss_weights(step, total_steps, cfg.fine)
            metrics = train_step(model, batch, optimizer, scheduler, weights, step, cfg, info, autocast, cotrain)
            window_samples += cfg.train.batch_size
            bar.update(1)
            measured = "gn_action" in metrics  # gradient-norm steps are always logged
            if (step + 1) % cfg.train.log_every == 0 or step == start_step or step + 1 == total_steps or measured:
                metrics = mean_across_ranks(metrics, info)
                elapsed = max(1e-9, time.time() - window_start)
                metrics.update({"epoch": (step + 1) / stream.batches_per_epoch, "samples_per_s": window_samples / elapsed})
                window_start, window_samples = time.time(), 0
                logger.log(step + 1, metrics)
                bar.set_postfix(loss=f"{metrics['loss']:.4f}", act=f"{metrics['L_action']:.4f}")
            last = metrics
            done = step + 1 == total_steps
            # a sharded policy runs forward on every rank together (each gathers the layers)
            if val_set is not None and (info.is_main or sharded) and (done or (cfg.train.eval_every and (step + 1) % cfg.train.eval_every == 0)):
                eval_metrics = evaluate(policy, val_set, cfg, device, autocast, weights.phase)
                logger.log(step + 1, eval_metrics, prefix="eval")
            barrier(info)
            if (step + 1) % cfg.train.ckpt_every == 0 or done:
                path = checkpoint(step + 1)
        bar.close()
        logger.close()
        return TrainResult(run_dir=run_dir, steps=total_steps, checkpoint=path, last=last, eval=eval_metrics)
    finally:
        locks.close()
        cleanup_distributed()
