"""The training loop: build, resume, loop, reading top to bottom (nanoGPT style); it knows no method.

``train(cfg)`` = ``build_run`` (data, policy, objectives, optimiser) -> ``restore`` (the latest
checkpoint, or a fresh start) -> ``train_loop``. A step (``train_step``) is the policy's forward,
the sum of the objectives' weighted terms, backward, clip and AdamW; what each objective does
around it (Eq. (total) with FINE's schedule, gradient balance and per-group clip; the grounding
co-training; the next one) lives in ``finevln.train.objectives``, and what a step logs is written
as it comes, by name.

It runs in one process or under ``torchrun --nproc_per_node N``; each rank takes
``batch_size / N`` samples of every global batch (a ``DistributedSampler`` over one seeded
permutation per epoch), DDP averages the gradients, so N ranks follow the one-process run.
``train.strategy=fsdp`` shards parameters, gradients and optimizer state instead (``fsdp.py``);
the step is the same.
Resume is exact: model, optimizer, schedule, every RNG, each objective's state and the data
position (the sampler is a pure function of seed, epoch and step) come back from the latest
checkpoint.
"""

from __future__ import annotations

import contextlib
import functools
import math
import operator
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from finevln.backbones import FinePolicy, build_policy
from finevln.core.batch import DataDims, NavBatch
from finevln.core.config import ConfigError, to_dict
from finevln.core.errors import FinevlnError
from finevln.core.io import atomic_write_json, read_json
from finevln.train.batches import BatchStream, collate_of
from finevln.train.checkpoint import (META_FILE, code_change, latest_checkpoint, load_model_weights, load_rank_state,
                                     load_sharded_state, rng_state, save_checkpoint, set_rng_state)
from finevln.train.config import ExperimentConfig, check_schema, config_differences, with_absolute_paths
from finevln.train.sources.base import NavDataset
from finevln.train.distributed import DistInfo, any_rank, barrier, cleanup_distributed, mean_across_ranks, setup_distributed
from finevln.train.fsdp import plain, rng_snapshot, shard_policy
from finevln.train.logger import RunLogger
from finevln.train.optim import build_optimizer, group_rates, lr_factor, total_steps_for
from finevln.train.objectives import (Objective, ObjectiveSetup, StepContext, build_objectives, clip_limit,
                                      objective_states, parameter_groups, start_from_pretrained)


class NonFiniteLossError(FinevlnError, FloatingPointError):
    """A loss term became NaN or infinite; training stopped, the last good checkpoint is kept."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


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
    if cfg.fine.attached and dims.num_slots != cfg.fine.num_slots:
        raise ConfigError(f"data gives {dims.num_slots} landmark slots, fine.num_slots={cfg.fine.num_slots}")
    if cfg.fine.trains_aux and not dims.has_fine_targets:
        raise ConfigError(f"fine.method={cfg.fine.method} trains L_exp and L_imp, but the data source has no FINE targets")


def make_policy(cfg: ExperimentConfig, dims: DataDims) -> FinePolicy:
    return build_policy(cfg.backbone, cfg.fine, feature_dim=dims.feature_dim, grid_hw=dims.grid_hw,
                        text_dim=dims.text_dim, semantic_dim=dims.semantic_dim, geometric_dim=dims.geometric_dim)




# ---- one step -------------------------------------------------------------------------------

@dataclass
class StepParts:
    """What a training step acts on."""

    model: torch.nn.Module  # the policy, its DDP wrapper, or the FSDP-sharded policy
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    objectives: list[Objective]
    info: DistInfo
    autocast: Any
    grad_clip: float  # the limit of the one clip over what the objectives leave (inf: none)


def forward_kwargs(objectives: list[Objective], step: int) -> dict[str, Any]:
    """The policy's forward arguments at ``step``, from every objective (FINE: the phase)."""
    kwargs: dict[str, Any] = {}
    for objective in objectives:
        kwargs.update(objective.forward_kwargs(step))
    return kwargs


def check_finite(terms: dict[str, torch.Tensor], step: int, info: DistInfo) -> None:
    """Stop at a non-finite weighted term on any rank (named, with its value), before it reaches
    a gradient; the last good checkpoint stays the latest."""
    bad = [name for name, v in terms.items() if not torch.isfinite(v.detach()).all()]
    if any_rank(bool(bad), info):
        what = ", ".join(f"L_{n} = {float(terms[n].detach())}" for n in bad) or "a loss term on another rank"
        raise NonFiniteLossError(f"step {step + 1}: non-finite loss ({what}); stopped, the last good checkpoint is kept")


def train_step(parts: StepParts, batch: NavBatch, step: int) -> dict[str, float]:
    """One optimisation step; the objectives' hooks run in the order ``objectives/base.py`` gives.
    Returns what the step logs: the loss, the policy's terms, the objectives' logs, the gradient
    norm of the one clip and the learning rates."""
    model, objectives, info, optimizer = parts.model, parts.objectives, parts.info, parts.optimizer
    model.train()
    kwargs = forward_kwargs(objectives, step)
    ctx = StepContext(model=model, policy=model.module if hasattr(model, "module") else model, batch=batch, step=step,
                      info=info, autocast=parts.autocast, optimizer=optimizer, forward_kwargs=kwargs,
                      rng=rng_snapshot(info.device))
    with parts.autocast:
        out = model(batch, **kwargs)
    terms: dict[str, torch.Tensor] = {}
    logs: dict[str, float] = {}
    for objective in objectives:
        more_terms, more_logs = objective.loss(ctx, out)
        terms.update(more_terms)
        logs.update(more_logs)
    check_finite(terms, step, info)
    loss = functools.reduce(operator.add, terms.values())  # in table order: Eq. (total) first
    optimizer.zero_grad(set_to_none=True)
    hooks: dict[str, float] = {}
    for objective in objectives:
        hooks.update(objective.before_backward(ctx, terms))
    rest = [v for k, v in terms.items() if k not in ctx.backpropagated]  # all, unless a hook did some
    remaining = loss if len(rest) == len(terms) else functools.reduce(operator.add, rest, loss.new_zeros(()))
    if remaining.requires_grad:
        remaining.backward()
    for objective in objectives:
        hooks.update(objective.after_backward(ctx, terms))
    params = [p for g in optimizer.param_groups for p in g["params"]]
    for objective in objectives:  # an objective may clip a group of its own and take it out
        params, more_logs = objective.before_optimizer_step(ctx, params)
        hooks.update(more_logs)
    # with FSDP the gradients are DTensor shards: the norm is the global one, a plain tensor here
    grad_norm = plain(torch.nn.utils.clip_grad_norm_(params, parts.grad_clip))
    if any_rank(not bool(torch.isfinite(grad_norm)), info):
        raise NonFiniteLossError(f"step {step + 1}: non-finite gradient norm ({float(grad_norm)}); stopped, the last "
                                 "good checkpoint is kept")
    lrs = {f"lr_{g['name']}": g["lr"] for g in optimizer.param_groups if not g["name"].endswith("_no_decay")}
    optimizer.step()
    parts.scheduler.step()
    policy_logs = {k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in out.logs().items()}
    return {"loss": float(loss.detach()), **policy_logs, **logs,
            "grad_norm": float(grad_norm), **lrs, **hooks}


@torch.no_grad()
def evaluate(policy: FinePolicy, dataset: NavDataset, cfg: ExperimentConfig, device: torch.device,
             autocast: Any, kwargs: dict[str, Any]) -> dict[str, float]:
    """Mean of the policy's terms over the first ``eval_batches`` batches of ``dataset`` in a
    fixed order (forward arguments ``kwargs``: the step's), under a forked RNG (the flow head
    draws noise), so evaluating never perturbs training."""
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
                out = policy(batch, **kwargs)
            for key, v in out.logs().items():
                sums[key] = sums.get(key, 0.0) + float(v)
            n_batches += 1
    policy.train()
    return {k: v / max(1, n_batches) for k, v in sums.items()}


# ---- build ----------------------------------------------------------------------------------

@dataclass
class Run:
    """One training run as ``build_run`` makes it."""

    cfg: ExperimentConfig
    info: DistInfo
    train_set: NavDataset
    val_set: NavDataset | None
    policy: FinePolicy
    objectives: list[Objective]
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    batches_per_epoch: int
    total_steps: int
    logger: RunLogger
    start: dict[str, Any] = field(default_factory=dict)  # where the policy started (run.json "grounding")
    meta: dict[str, Any] = field(default_factory=dict)  # what every checkpoint's meta.json records

    @property
    def run_dir(self) -> Path:
        return self.cfg.run_dir()

    @property
    def sharded(self) -> bool:
        return self.cfg.train.strategy == "fsdp"


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    checkpoint: Path | None
    last: dict[str, float]
    eval: dict[str, float]


def checkpoint_meta(cfg: ExperimentConfig, train_set: NavDataset, total_steps: int) -> dict[str, Any]:
    meta = {"dims": to_dict(train_set.dims), "total_steps": total_steps, "backbone": cfg.backbone.name,
            "fine_method": cfg.fine.method, "train_samples": len(train_set), "strategy": cfg.train.strategy,
            # the landmark parse the agent must repeat at inference (FINE keeps the parse)
            "landmark_parser": getattr(train_set, "landmark_parser", "gt")}
    if getattr(train_set, "frame_encoder", None):  # what made the frame features (the agent checks it)
        meta["frame_encoder"] = train_set.frame_encoder
    return meta


def build_run(cfg: ExperimentConfig, info: DistInfo,
              datasets: tuple[NavDataset, NavDataset | None] | None = None) -> Run:
    """The data, the policy (identical on every rank, started where ``grounding.pretrain`` says,
    on its device, sharded under FSDP), its objectives, the optimiser and the schedule."""
    if datasets is None:
        from finevln.train.sources import build_datasets

        datasets = build_datasets(cfg)
    train_set, val_set = datasets
    check_dims(cfg, train_set.dims)
    device = info.device
    seed_everything(cfg.train.seed)  # identical initial weights on every rank
    policy = make_policy(cfg, train_set.dims)
    policy.backbone.fit_to_data(train_set)  # class weights / waypoint statistics (buffers)
    start = start_from_pretrained(policy, cfg, info)  # before .to(): loads CPU weights
    policy.to(device)
    if cfg.train.strategy == "fsdp":  # before the optimizer: sharding replaces the parameters by their shards
        group_rates(policy, cfg)
        shard_policy(policy, device, info.world_size, bf16=uses_bf16(cfg, device))
    batches_per_epoch = BatchStream(train_set, cfg.train.batch_size, info, cfg.train.seed).batches_per_epoch
    total_steps = total_steps_for(cfg, batches_per_epoch)
    objectives = build_objectives(policy, ObjectiveSetup(cfg, info, total_steps, start))
    optimizer = build_optimizer(policy, cfg, device, parameter_groups(objectives))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total_steps, cfg.train.warmup_steps, cfg.train.min_lr_ratio))
    return Run(cfg=cfg, info=info, train_set=train_set, val_set=val_set, policy=policy, objectives=objectives,
               optimizer=optimizer, scheduler=scheduler, batches_per_epoch=batches_per_epoch, total_steps=total_steps,
               logger=RunLogger(cfg.run_dir(), enabled=info.is_main), start=start,
               meta=checkpoint_meta(cfg, train_set, total_steps))


# ---- resume ---------------------------------------------------------------------------------

def continue_from(run: Run, ckpt: Path) -> None:
    """Start ``run`` where another run's checkpoint ``ckpt`` ended (the previous DAgger round):
    its weights and buffers, its optimiser state (Adam's moments) and each objective's state; the
    learning-rate schedule and the step count start afresh (each round is a schedule of its own)."""
    if run.sharded:
        raise ConfigError(f"{ckpt}: continuing from another run's checkpoint needs train.strategy=ddp")
    state = load_rank_state(ckpt, run.info.rank)
    load_model_weights(run.policy, ckpt)
    run.optimizer.load_state_dict(state["optimizer"])
    for group, base in zip(run.optimizer.param_groups, run.scheduler.base_lrs):  # the fresh schedule's step 0
        group["initial_lr"] = base
        group["lr"] = base * lr_factor(0, run.total_steps, run.cfg.train.warmup_steps, run.cfg.train.min_lr_ratio)
    saved = objective_states(state)
    for objective in run.objectives:
        objective.load_state_dict(saved.get(objective.name, {}))
    run.meta["continued_from"] = str(ckpt)


def restore(run: Run, ckpt: Path | None, init_from: Path | None = None) -> tuple[int, dict[str, str] | None]:
    """Resume ``run`` from checkpoint ``ckpt`` (model, optimizer, schedule, every RNG, each
    objective's state; the log cut back to its step): (its step, the code change to report, if
    any). Without a checkpoint: seed this rank's noise and start at step 0, from ``init_from``
    when given (``continue_from``)."""
    cfg, info = run.cfg, run.info
    if ckpt is None:
        seed_everything(cfg.train.seed + 1000 * info.rank)  # per-rank seeds for noise / dropout
        if init_from is not None:
            continue_from(run, init_from)
        return 0, None
    diffs = config_differences(check_schema(read_json(ckpt / "config.json"), ckpt), cfg)
    if diffs:
        raise ConfigError(f"{ckpt}: checkpoint was trained with another config; refusing to resume. "
                          "Differences: " + "; ".join(diffs[:10]) + ". Use another output_dir or --no-resume.")
    state = load_rank_state(ckpt, info.rank)
    saved = objective_states(state)
    for objective in run.objectives:
        objective.load_state_dict(saved.get(objective.name, {}))
    if run.sharded:
        load_sharded_state(ckpt, run.policy, run.optimizer)
    else:
        load_model_weights(run.policy, ckpt)
        run.optimizer.load_state_dict(state["optimizer"])
    run.scheduler.load_state_dict(state["scheduler"])
    set_rng_state(state["rng"])
    start_step = int(state["step"])
    continued = read_json(ckpt / META_FILE).get("continued_from") if (ckpt / META_FILE).is_file() else None
    if continued:  # a DAgger round resumed: it still started from the previous round
        run.meta["continued_from"] = continued
    run.logger.truncate(start_step)
    code = None
    if start_step < run.total_steps:  # the run key has no code version: say so, and record it in run.json
        code = code_change(ckpt)
        if code and info.is_main:
            print(f"train: resuming {run.run_dir} at step {start_step} under other code than its checkpoint's "
                  f"(checkpoint {code['checkpoint_git_sha']}, now {code['git_sha']})", file=sys.stderr)
    elif (run.run_dir / "run.json").is_file():  # a finished run trains no more: keep what its resume said
        code = read_json(run.run_dir / "run.json").get("resumed_under_other_code")
    return start_step, code


def record_run(run: Run, start_step: int, code: dict[str, str] | None) -> None:
    """run.json: the resolved config, the data, the schedule, where the policy started and its objectives."""
    if not run.info.is_main:
        return
    atomic_write_json(run.run_dir / "run.json", {
        "config": to_dict(run.cfg), "dims": to_dict(run.train_set.dims), "world_size": run.info.world_size,
        "total_steps": run.total_steps, "batches_per_epoch": run.batches_per_epoch,
        "train_samples": len(run.train_set), "resumed_from": start_step, "grounding": run.start,
        "objectives": {o.name: o.record for o in run.objectives},
        **({"continued_from": run.meta["continued_from"]} if "continued_from" in run.meta else {}),
        **({"resumed_under_other_code": code} if code else {})})


def save_run_checkpoint(run: Run, step: int) -> Path:
    """Every rank: its state (optimizer, schedule, RNG, step, the objectives'). Under FSDP the
    optimizer goes into the sharded checkpoint with the model, and the full weights (what eval
    and export read) are gathered at the last step only."""
    rank_state: dict[str, Any] = {"scheduler": run.scheduler.state_dict(), "rng": rng_state(), "step": step}
    if not run.sharded:
        rank_state["optimizer"] = run.optimizer.state_dict()
    rank_state["objectives"] = {o.name: o.state_dict() for o in run.objectives}
    return save_checkpoint(run.run_dir, step, run.policy, run.cfg, rank_state=rank_state, rank=run.info.rank,
                           world_size=run.info.world_size, meta=run.meta, keep=run.cfg.train.keep_checkpoints,
                           barrier=lambda: barrier(run.info), sharded_optimizer=run.optimizer if run.sharded else None,
                           full_weights=not run.sharded or step == run.total_steps or step in run.cfg.train.keep_steps,
                           protect=tuple(run.cfg.train.keep_steps))


# ---- loop -----------------------------------------------------------------------------------

def data_parallel(run: Run) -> torch.nn.Module:
    """What a step calls: the policy under DDP across ranks; the policy itself in one process and
    under FSDP (the policy is the sharded module)."""
    if run.info.enabled and not run.sharded:
        device = run.info.device
        return torch.nn.parallel.DistributedDataParallel(
            run.policy, device_ids=[device.index] if device.type == "cuda" else None, broadcast_buffers=False)
    return run.policy


def train_loop(run: Run, start_step: int, ckpt: Path | None) -> TrainResult:
    """Steps ``start_step`` .. ``total_steps`` - 1: log, evaluate and checkpoint as configured."""
    from tqdm.auto import tqdm

    cfg, info, device = run.cfg, run.info, run.info.device
    if start_step < run.total_steps:
        for objective in run.objectives:
            objective.before_training(run.policy, run.train_set)
    batches = iter(BatchStream(run.train_set, cfg.train.batch_size, info, cfg.train.seed, start_step))
    parts = StepParts(model=data_parallel(run), optimizer=run.optimizer, scheduler=run.scheduler,
                      objectives=run.objectives, info=info, autocast=autocast_for(cfg, device), grad_clip=clip_limit(cfg))
    last: dict[str, float] = {}
    eval_metrics: dict[str, float] = {}
    path = ckpt
    bar = tqdm(total=run.total_steps, initial=start_step, disable=not (info.is_main and cfg.train.progress),
               desc=cfg.name, dynamic_ncols=True)
    window_start, window_samples = time.time(), 0
    for step in range(start_step, run.total_steps):
        metrics = train_step(parts, next(batches).to(device), step)
        window_samples += cfg.train.batch_size
        bar.update(1)
        done = step + 1 == run.total_steps
        if (step + 1) % cfg.train.log_every == 0 or step == start_step or done or \
                any(o.logs_step(step) for o in run.objectives):
            metrics = mean_across_ranks(metrics, info)
            elapsed = max(1e-9, time.time() - window_start)
            metrics.update({"epoch": (step + 1) / run.batches_per_epoch, "samples_per_s": window_samples / elapsed})
            window_start, window_samples = time.time(), 0
            run.logger.log(step + 1, metrics)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}")
        last = metrics
        # a sharded policy runs forward on every rank together (each gathers the layers)
        if run.val_set is not None and (info.is_main or run.sharded) and \
                (done or (cfg.train.eval_every and (step + 1) % cfg.train.eval_every == 0)):
            eval_metrics = evaluate(run.policy, run.val_set, cfg, device, parts.autocast,
                                    forward_kwargs(run.objectives, step))
            run.logger.log(step + 1, eval_metrics, prefix="eval")
        barrier(info)
        if (step + 1) % cfg.train.ckpt_every == 0 or done or step + 1 in cfg.train.keep_steps:
            path = save_run_checkpoint(run, step + 1)
    bar.close()
    run.logger.close()
    return TrainResult(run_dir=run.run_dir, steps=run.total_steps, checkpoint=path, last=last, eval=eval_metrics)


def train(cfg: ExperimentConfig, *, resume: bool = True,
          datasets: tuple[NavDataset, NavDataset | None] | None = None, wait: bool = False,
          init_from: Path | None = None) -> TrainResult:
    """Train ``cfg``; ``datasets`` overrides the configured data source (train, val); a run with
    no checkpoint of its own starts from checkpoint ``init_from`` when given (``continue_from``:
    a DAgger round after the previous one).

    Each rank holds an exclusive lock on the run directory while it trains, so a second
    ``finevln train`` on the same run is refused (``LockedError`` naming the holder's pid) or,
    with ``wait``, waits for the first to finish and then resumes from its checkpoint."""
    from finevln.core.locks import output_lock, rank_lock_name

    cfg = with_absolute_paths(cfg)  # the run folder's config works from any directory
    info = setup_distributed(cfg.train.device, group_for_one=cfg.train.strategy == "fsdp")
    locks = contextlib.ExitStack()
    try:
        locks.enter_context(output_lock(cfg.run_dir(), f"finevln train {cfg.name} (rank {info.rank})", wait=wait,
                                        name=rank_lock_name(info.rank), log=print))
        run = build_run(cfg, info, datasets)
        ckpt = latest_checkpoint(run.run_dir) if resume else None
        start_step, code = restore(run, ckpt, init_from)
        record_run(run, start_step, code)
        return train_loop(run, start_step, ckpt)
    finally:
        locks.close()
        cleanup_distributed()
