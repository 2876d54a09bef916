"""Pretraining of the frozen vision tower on random views of the TRAINING houses only.

Labels come from the simulator: per-patch semantic class (the majority class of the pixels
in the patch) and per-patch depth (log of the mean metric depth in the patch). Never the
demonstrations, never validation houses: the paper keeps backbone pretraining unchanged
across budgets and only subsamples the VLN fine-tuning set, so every budget and method
reuses one cached tower (``<data>/vision_tower/``, keyed by a data hash).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from finevln.core.config import NonNegFloat, NonNegInt, PosFloat, PosInt, to_dict
from finevln.core.errors import IntegrityError
from finevln.core.io import atomic_path, atomic_write_json, sha256_file
from finevln.encoders.vision.tower import TOWER_META, TOWER_WEIGHTS, VisionTower, VisionTowerConfig, load_vision_tower

MIN_DEPTH_M = 0.05
MAX_DEPTH_M = 20.0


@dataclass(frozen=True)
class PretrainConfig:
    num_views: PosInt = 3000  # training views rendered at random poses in the training houses
    val_views: NonNegInt = 300  # held-out views (other poses, same houses) for the reported accuracy
    epochs: PosInt = 5
    batch_size: PosInt = 64
    lr: PosFloat = 1e-3
    weight_decay: NonNegFloat = 0.05
    warmup_steps: NonNegInt = 20
    depth_weight: NonNegFloat = 1.0  # loss = CE(semantic) + depth_weight * MSE(log depth)
    # Walls and floor cover most patches; weighting the cross-entropy by the inverse square root
    # of each class's patch frequency keeps the rare landmark categories from being ignored.
    class_balance: bool = True
    seed: int = 0


def patch_targets(semantic: np.ndarray, depth: np.ndarray, grid: int, num_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel labels -> per-patch targets.

    semantic ``(N, H, W)`` int class ids, depth ``(N, H, W)`` metres ->
    (majority class ``(N, Np)`` int64, log mean depth ``(N, Np)`` float32)."""
    sem = torch.as_tensor(np.asarray(semantic)).long()
    dep = torch.as_tensor(np.asarray(depth, dtype=np.float32))
    if sem.shape != dep.shape or sem.ndim != 3:
        raise ValueError(f"semantic {tuple(sem.shape)} and depth {tuple(dep.shape)} must both be (N, H, W)")
    n, h, w = sem.shape
    if h % grid or w % grid:
        raise ValueError(f"label size {h}x{w} is not divisible by the patch grid {grid}")
    if sem.min() < 0 or sem.max() >= num_classes:
        raise ValueError(f"semantic ids must lie in [0, {num_classes}), got [{int(sem.min())}, {int(sem.max())}]")
    ph, pw = h // grid, w // grid
    classes = []
    for start in range(0, n, 256):  # chunks keep the one-hot small
        s = sem[start : start + 256].reshape(-1, grid, ph, grid, pw).permute(0, 1, 3, 2, 4).reshape(-1, grid * grid, ph * pw)
        counts = nn.functional.one_hot(s, num_classes).sum(2)  # (n, Np, C)
        classes.append(counts.argmax(-1))
    d = dep.clamp(MIN_DEPTH_M, MAX_DEPTH_M).reshape(n, grid, ph, grid, pw).mean((2, 4)).reshape(n, grid * grid)
    return torch.cat(classes, 0), d.log()


def _lr_at(step: int, total: int, cfg: PretrainConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


@torch.no_grad()
def evaluate_tower(tower: VisionTower, rgb: np.ndarray, classes: torch.Tensor, log_depth: torch.Tensor,
                   first_object_class: int = 3) -> dict[str, float]:
    """Patch semantic accuracy (overall, mean over classes, on object patches: classes from
    ``first_object_class`` on, i.e. not floor / wall / ceiling), the majority-class baseline,
    depth RMSE (log) and mean relative depth error on a set of views."""
    tower.eval()
    correct = total = 0
    hits: dict[int, int] = {}
    seen: dict[int, int] = {}
    sq = rel = 0.0
    for start in range(0, len(rgb), 128):
        feats = tower.forward_features(tower.preprocess(rgb[start : start + 128]))
        logits, pred_depth = tower.heads(feats)
        target_c, target_d = classes[start : start + 128], log_depth[start : start + 128]
        right = logits.argmax(-1) == target_c
        correct += int(right.sum())
        for c in target_c.unique().tolist():
            sel = target_c == c
            hits[c] = hits.get(c, 0) + int(right[sel].sum())
            seen[c] = seen.get(c, 0) + int(sel.sum())
        total += target_c.numel()
        sq += float(((pred_depth - target_d) ** 2).sum())
        rel += float(((pred_depth.exp() - target_d.exp()).abs() / target_d.exp()).sum())
    majority = int(torch.bincount(classes.flatten()).max()) / max(1, classes.numel())
    per_class = [hits[c] / seen[c] for c in sorted(seen) if seen[c]]
    object_hits = sum(hits[c] for c in seen if c >= first_object_class)
    object_seen = sum(seen[c] for c in seen if c >= first_object_class)
    return {
        "semantic_accuracy": correct / max(1, total),
        "mean_class_accuracy": sum(per_class) / max(1, len(per_class)),
        "object_patch_accuracy": object_hits / object_seen if object_seen else float("nan"),
        "object_patches": object_seen,
        "majority_class_accuracy": majority,
        "log_depth_rmse": math.sqrt(sq / max(1, total)),
        "depth_abs_rel": rel / max(1, total),
    }


def pretrain_tower(
    train_views: dict[str, np.ndarray],
    val_views: dict[str, np.ndarray] | None,
    tower_cfg: VisionTowerConfig,
    cfg: PretrainConfig,
    progress: Callable[[int, int, float], None] | None = None,
) -> tuple[VisionTower, dict[str, Any]]:
    """Train a tower on views ``dict(rgb (N,H,W,3) uint8, depth (N,H,W), semantic (N,H,W))``.

    Returns the frozen tower and metrics (training loss, held-out accuracy)."""
    for key in ("rgb", "depth", "semantic"):
        if key not in train_views:
            raise ValueError(f"training views miss {key!r}; sample_random_views must return rgb, depth, semantic")
    torch.manual_seed(cfg.seed)
    tower = VisionTower(tower_cfg)
    classes, log_depth = patch_targets(train_views["semantic"], train_views["depth"], tower_cfg.grid, tower_cfg.num_classes)
    rgb = np.asarray(train_views["rgb"])
    n = len(rgb)
    decay = [p for name, p in tower.named_parameters() if p.ndim >= 2 and "pos" not in name]
    no_decay = [p for name, p in tower.named_parameters() if not (p.ndim >= 2 and "pos" not in name)]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr
    )
    weights = None
    if cfg.class_balance:
        freq = torch.bincount(classes.flatten(), minlength=tower_cfg.num_classes).double()
        freq = freq / freq.sum()
        w = torch.where(freq > 0, freq.clamp(min=1e-12).rsqrt(), torch.zeros_like(freq))
        weights = (w / (w * freq).sum()).float()  # frequency-weighted mean 1
    steps_per_epoch = max(1, n // cfg.batch_size)
    total = steps_per_epoch * cfg.epochs
    gen = torch.Generator().manual_seed(cfg.seed)
    step, started, last_loss = 0, time.time(), float("nan")
    tower.train()
    for _epoch in range(cfg.epochs):
        order = torch.randperm(n, generator=gen)
        for b in range(steps_per_epoch):
            idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size].numpy()
            batch_rgb = torch.as_tensor(rgb[idx])
            if torch.rand((), generator=gen) < 0.5:  # horizontal flip: labels flip with the pixels
                batch_rgb = batch_rgb.flip(2)
                target_c = classes[idx].view(-1, tower_cfg.grid, tower_cfg.grid).flip(2).reshape(len(idx), -1)
                target_d = log_depth[idx].view(-1, tower_cfg.grid, tower_cfg.grid).flip(2).reshape(len(idx), -1)
            else:
                target_c, target_d = classes[idx], log_depth[idx]
            for group in opt.param_groups:
                group["lr"] = _lr_at(step, total, cfg)
            logits, pred_depth = tower.heads(tower.forward_features(tower.preprocess(batch_rgb)))
            ce = nn.functional.cross_entropy(logits.flatten(0, 1), target_c.flatten(), weight=weights)
            loss = ce + cfg.depth_weight * nn.functional.mse_loss(pred_depth, target_d)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"vision pretraining: loss is {float(loss)} at step {step}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(tower.parameters(), 1.0)
            opt.step()
            step += 1
            last_loss = float(loss.detach())
            if progress is not None:
                progress(step, total, last_loss)
    metrics: dict[str, Any] = {"steps": step, "final_train_loss": last_loss, "train_seconds": time.time() - started,
                               "train_views": n}
    metrics["train"] = evaluate_tower(tower, rgb[: min(n, 500)], classes[:500], log_depth[:500])
    if val_views is not None and len(val_views["rgb"]):
        vc, vd = patch_targets(val_views["semantic"], val_views["depth"], tower_cfg.grid, tower_cfg.num_classes)
        metrics["heldout"] = evaluate_tower(tower, np.asarray(val_views["rgb"]), vc, vd)
        metrics["heldout_views"] = int(len(val_views["rgb"]))
    tower.requires_grad_(False)
    return tower.eval(), metrics


def data_hash(scene_keys: list[str], tower_cfg: VisionTowerConfig, cfg: PretrainConfig) -> str:
    """What the cached tower depends on: the training scenes, the tower and pretraining configs."""
    blob = json.dumps({"scenes": sorted(scene_keys), "tower": to_dict(tower_cfg), "pretrain": to_dict(cfg)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def save_tower(tower: VisionTower, directory: str | Path, meta: dict[str, Any]) -> None:
    """Weights (safetensors) then metadata, each written atomically; the metadata goes last,
    so a directory with a ``tower.json`` always holds complete weights."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in tower.state_dict().items()}
    with atomic_path(directory / TOWER_WEIGHTS) as tmp:
        save_file(state, str(tmp))
        digest = sha256_file(tmp)  # of the bytes this process wrote, before they are in place
    atomic_write_json(directory / TOWER_META, {**meta, "tower": to_dict(tower.cfg), "weights_sha256": digest})


def cached_tower(directory: str | Path, expected_hash: str,
                 log: Callable[[str], None] = lambda m: None) -> VisionTower | None:
    """The tower cached in ``directory`` if its data hash matches and its weights match their
    recorded SHA-256, else None (``log`` says why a tower that is there is not reused)."""
    meta_path = Path(directory) / TOWER_META
    if not meta_path.is_file() or not (Path(directory) / TOWER_WEIGHTS).is_file():
        return None
    meta = json.loads(meta_path.read_text())
    if meta.get("data_hash") != expected_hash:
        return None
    try:
        return load_vision_tower(directory)
    except IntegrityError as e:
        log(f"vision tower: rebuilding it; the cached one is not reused ({e})")
        return None
