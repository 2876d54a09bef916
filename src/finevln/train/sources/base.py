"""What training reads: a dataset of per-step samples and the collate that makes a ``NavBatch``.

``NavDataset`` is the protocol every data source satisfies (the prepared store's loader, the
in-memory demonstration dataset, the synthetic one): ``len``, ``__getitem__(i) -> Sample``
(a dict of tensors for one step t of one demonstration, keyed by ``NavBatch`` field names,
FINE targets under ``fine.<field>``), ``dims`` and ``action_counts()``. ``collate_samples``
pads and stacks samples into a ``NavBatch``; data sources are chosen by name through
``DATA_SOURCES`` (``finevln.train.sources``).
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from finevln.core.batch import DataDims, FineTargets, NavBatch
from finevln.core.actions import NUM_ACTIONS, Action


Sample = dict[str, torch.Tensor]
IGNORE = -100


@runtime_checkable
class NavDataset(Protocol):
    dims: DataDims

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...

    def action_counts(self) -> torch.Tensor:
        """(NUM_ACTIONS,) counts of a_t over all samples (for the STOP-imbalance remedy)."""


FINE_FIELDS = tuple(f.name for f in fields(FineTargets) if f.name != "future_frame")  # dense samples
NAV_FIELDS = tuple(f.name for f in fields(NavBatch) if f.name != "fine")


def collate_samples(samples: Sequence[Sample]) -> NavBatch:
    """Stack samples; pad instruction tokens to the longest (mask False) and counterfactual
    negatives to the most numerous (valid False)."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    out: dict[str, torch.Tensor] = {}
    li = max(int(s["instruction_ids"].shape[0]) for s in samples)
    for name in NAV_FIELDS:
        if name in ("instruction_ids", "instruction_mask"):
            rows = []
            for s in samples:
                x = s[name]
                rows.append(torch.nn.functional.pad(x, (0, li - x.shape[0])))
            out[name] = torch.stack(rows)
        else:
            out[name] = torch.stack([s[name] for s in samples])
    fine = None
    if "fine.positive" in samples[0]:
        fd: dict[str, torch.Tensor] = {}
        k = max(int(s["fine.counterfactual"].shape[0]) for s in samples)
        for name in FINE_FIELDS:
            if name in ("counterfactual", "counterfactual_valid"):
                rows = []
                for s in samples:
                    x = s[f"fine.{name}"]
                    pad = [0, 0] * (x.ndim - 1) + [0, k - x.shape[0]]
                    rows.append(torch.nn.functional.pad(x, pad))
                fd[name] = torch.stack(rows)
            else:
                fd[name] = torch.stack([s[f"fine.{name}"] for s in samples])
        fine = FineTargets(**fd)
    return NavBatch(**out, fine=fine)


def history_window(features: torch.Tensor, t: int, frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``frames`` frames before t, oldest first, left-padded with zeros (mask False).
    features (T+1, Np, Df) -> ((frames, Np, Df), (frames,) bool)."""
    np_, df = features.shape[1:]
    hist = torch.zeros(frames, np_, df, dtype=torch.float32)
    mask = torch.zeros(frames, dtype=torch.bool)
    start = max(0, t - frames)
    n = t - start
    if n:
        hist[frames - n:] = features[start:t].float()
        mask[frames - n:] = True
    return hist, mask


def action_chunk(actions: np.ndarray, t: int, chunk: int) -> torch.Tensor:
    """a_t, a_{t+1}, ..., a_{t+C-1}, IGNORE past the end (a_t first)."""
    out = torch.full((chunk,), IGNORE, dtype=torch.long)
    seg = torch.as_tensor(np.asarray(actions[t : t + chunk], dtype=np.int64))
    out[: len(seg)] = seg
    return out


def count_actions(actions: Sequence[np.ndarray]) -> torch.Tensor:
    counts = torch.zeros(NUM_ACTIONS, dtype=torch.long)
    for a in actions:
        counts += torch.bincount(torch.as_tensor(np.asarray(a, dtype=np.int64)), minlength=NUM_ACTIONS)[:NUM_ACTIONS]
    return counts


class SyntheticDataset:
    landmark_parser = "none"  # random landmark embeddings, no phrases

    def __init__(self, cfg: Any, num_slots: int, history_frames: int, chunk: int,
                 future_offset: int = 10) -> None:
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        np_ = cfg.grid * cfg.grid
        self.dims = DataDims(cfg.feature_dim, (cfg.grid, cfg.grid), cfg.text_dim, cfg.feature_dim,
                             cfg.geometric_dim, num_slots, history_frames, chunk, True)
        # The expert's rule is fixed across seeds, so another seed draws held-out episodes of the same task.
        teacher = np.random.default_rng(12345).standard_normal((NUM_ACTIONS, cfg.feature_dim)).astype(np.float32)
        self.episodes = []
        for e in range(cfg.num_episodes):
            n = cfg.episode_length
            feats = rng.standard_normal((n, np_, cfg.feature_dim)).astype(np.float32)
            actions = (feats.mean(1) @ teacher.T).argmax(1) % 3 + 1  # FORWARD / LEFT / RIGHT
            actions[-1] = int(Action.STOP)
            feats[-1] += 2.0 * teacher[int(Action.STOP)]  # the last frame looks like a stop
            yaw = np.cumsum(np.where(actions == 2, math.radians(15), np.where(actions == 3, -math.radians(15), 0.0)))
            yaw = np.concatenate([[0.0], yaw[:-1]])
            fwd = (actions == 1) * 0.25
            pos = np.zeros((n, 3))
            for t in range(1, n):
                pos[t] = pos[t - 1] + fwd[t - 1] * np.array([math.cos(yaw[t - 1]), 0.0, -math.sin(yaw[t - 1])])
            boxes = rng.uniform(0, 0.5, (n, num_slots, 2))
            boxes = np.concatenate([boxes, boxes + rng.uniform(0.2, 0.5, (n, num_slots, 2))], -1).clip(0, 1)
            self.episodes.append(dict(
                features=torch.from_numpy(feats),
                geometric=torch.from_numpy(rng.standard_normal((n, np_, cfg.geometric_dim)).astype(np.float32)),
                actions=actions.astype(np.int64), positions=pos, yaws=yaw,
                instruction=torch.as_tensor(rng.integers(1000, 2000, cfg.instruction_tokens), dtype=torch.long),
                landmark_text=torch.from_numpy(rng.standard_normal((num_slots, cfg.text_dim)).astype(np.float32)),
                landmark_valid=torch.as_tensor(np.arange(num_slots) < max(1, num_slots // 2)),
                boxes=torch.from_numpy(boxes.astype(np.float32)),
                patch_mask=torch.from_numpy(rng.random((n, num_slots, np_)) < 0.3),
                counterfactual=torch.from_numpy(rng.standard_normal((n, cfg.counterfactuals, cfg.feature_dim)).astype(np.float32)),
            ))
        self.index = [(e, t) for e, ep in enumerate(self.episodes) for t in range(len(ep["actions"]))]
        self.history_frames, self.chunk, self.future_offset = history_frames, chunk, future_offset

    def __len__(self) -> int:
        return len(self.index)

    def action_counts(self) -> torch.Tensor:
        return count_actions([ep["actions"] for ep in self.episodes])

    def __getitem__(self, index: int) -> Sample:
        from finevln.core.motion import relative_waypoints

        e, t = self.index[index]
        ep = self.episodes[e]
        last = len(ep["actions"]) - 1
        tp = min(t + self.future_offset, last)
        hist, hmask = history_window(ep["features"], t, self.history_frames)
        traj, tmask = relative_waypoints(ep["positions"], ep["yaws"], t, self.chunk)
        mask = ep["patch_mask"][tp] & ep["landmark_valid"][:, None]
        pos_mask = mask[0]
        pooled = (ep["features"][tp] * pos_mask[:, None]).sum(0) / pos_mask.sum().clamp(min=1)
        return {
            "instruction_ids": ep["instruction"], "instruction_mask": torch.ones_like(ep["instruction"], dtype=torch.bool),
            "history_features": hist, "history_mask": hmask, "current_features": ep["features"][t],
            "landmark_text": ep["landmark_text"], "landmark_valid": ep["landmark_valid"],
            "current_boxes": ep["boxes"][t], "current_boxes_valid": ep["landmark_valid"].clone(),
            "action": torch.tensor(int(ep["actions"][t])), "action_chunk": action_chunk(ep["actions"], t, self.chunk),
            "trajectory": torch.from_numpy(traj), "trajectory_mask": torch.from_numpy(tmask),
            "stop": torch.tensor(float(ep["actions"][t] == Action.STOP)),
            "episode_index": torch.tensor(e), "step_index": torch.tensor(t),
            "fine.future_patch_mask": mask,
            "fine.future_semantic": ep["features"][tp][None].expand(mask.shape[0], -1, -1).clone(),
            "fine.future_geometric": ep["geometric"][tp][None].expand(mask.shape[0], -1, -1).clone(),
            "fine.future_box": ep["boxes"][tp], "fine.positive": pooled,
            "fine.positive_valid": pos_mask.any(), "fine.episode_index": torch.tensor(e),
            "fine.counterfactual": ep["counterfactual"][t],
            "fine.counterfactual_valid": torch.ones(ep["counterfactual"].shape[1], dtype=torch.bool),
        }


def random_nav_batch(dims: DataDims, batch_size: int, instruction_tokens: int = 12, vocab: int = 2048,
                     counterfactuals: int = 2, with_fine: bool = True, seed: int = 0) -> NavBatch:
    """A random ``NavBatch`` of the given dims (for shape tests and throughput measurements)."""
    g = torch.Generator().manual_seed(seed)
    b, s, np_, c, th = batch_size, dims.num_slots, dims.num_patches, dims.chunk, dims.history_frames

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    def coin(*shape: int, p: float = 0.5) -> torch.Tensor:
        return torch.rand(*shape, generator=g) < p

    lo = torch.rand(b, s, 2, generator=g) * 0.5
    boxes = torch.cat([lo, lo + 0.1 + 0.4 * torch.rand(b, s, 2, generator=g)], -1).clamp(0, 1)
    actions = torch.randint(0, NUM_ACTIONS, (b, c), generator=g)
    hist_mask = coin(b, th, p=0.7)
    fine = None
    if with_fine:
        fine = FineTargets(
            future_patch_mask=coin(b, s, np_, p=0.3), future_semantic=randn(b, s, np_, dims.semantic_dim),
            future_geometric=randn(b, s, np_, dims.geometric_dim), future_box=boxes.clone(),
            positive=randn(b, dims.semantic_dim), positive_valid=coin(b, p=0.8), episode_index=torch.arange(b),
            counterfactual=randn(b, counterfactuals, dims.semantic_dim), counterfactual_valid=coin(b, counterfactuals),
        )
    return NavBatch(
        instruction_ids=torch.randint(1, vocab, (b, instruction_tokens), generator=g),
        instruction_mask=torch.ones(b, instruction_tokens, dtype=torch.bool),
        history_features=randn(b, th, np_, dims.feature_dim) * hist_mask[..., None, None],
        history_mask=hist_mask, current_features=randn(b, np_, dims.feature_dim),
        landmark_text=randn(b, s, dims.text_dim), landmark_valid=coin(b, s, p=0.7),
        current_boxes=boxes, current_boxes_valid=coin(b, s), action=actions[:, 0].clone(), action_chunk=actions,
        trajectory=randn(b, c, 3) * 0.3, trajectory_mask=coin(b, c, p=0.8), stop=(actions[:, 0] == 0).float(),
        episode_index=torch.arange(b), step_index=torch.randint(0, 50, (b,), generator=g), fine=fine,
    )
