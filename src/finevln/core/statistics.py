"""Statistics of a training set that models keep in buffers before training (bottom layer):
waypoint normalisation for trajectory heads, teacher-target standardisation for FINE.

A dataset here is anything with ``len()`` and ``[i]`` returning a sample dict of tensors
(``finevln.train.sources`` sources, or a plain list of samples).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def trajectory_statistics(dataset: Any, chunk: int, max_samples: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (C, 3) of the real waypoints per chunk position, over up to ``max_samples``
    samples spread evenly over the dataset (deterministic)."""
    n = len(dataset)
    if n == 0:
        raise ValueError("trajectory statistics of an empty dataset")
    picks = np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(np.int64))
    total = torch.zeros(chunk, 3, dtype=torch.float64)
    square = torch.zeros(chunk, 3, dtype=torch.float64)
    count = torch.zeros(chunk, 1, dtype=torch.float64)
    for i in picks:
        s = dataset[int(i)]
        traj, mask = s["trajectory"][:chunk].double(), s["trajectory_mask"][:chunk].double()[:, None]
        total += traj * mask
        square += traj * traj * mask
        count += mask
    mean = total / count.clamp(min=1)
    var = (square / count.clamp(min=1) - mean * mean).clamp(min=0)
    return mean.float(), var.sqrt().float()


def teacher_statistics(dataset: Any, max_samples: int = 2048, min_std: float = 1e-3) -> dict[str, torch.Tensor] | None:
    """Per-channel mean and std of the explicit targets s and g of Eq. (lexp), over the future
    patches B_{t+, j} of the valid slots of up to ``max_samples`` samples spread evenly over
    the (training) dataset (deterministic); ``None`` when the samples carry no cached targets.
    FINE standardises both teachers with them (``fine.standardize_targets``) so that the two
    terms of Eq. (lexp) and L_action start on comparable scales. A dataset whose samples carry
    frames instead of targets (online teachers) gives its targets through ``target_sample(i)``."""
    n = len(dataset)
    if n == 0:
        raise ValueError("teacher statistics of an empty dataset")
    picks = np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(np.int64))
    acc: dict[str, list[torch.Tensor]] = {}
    count = 0.0
    sample = getattr(dataset, "target_sample", dataset.__getitem__)
    for i in picks:
        s = sample(int(i))
        if "fine.future_semantic" not in s:
            return None
        mask = s["fine.future_patch_mask"].bool()  # (S, Np)
        if not mask.any():
            continue
        count += float(mask.sum())
        for key, name in (("fine.future_semantic", "semantic"), ("fine.future_geometric", "geometric")):
            value = s[key]
            if "fine.future_frame" in s:  # a frame pool (U, Np, D): slot j reads frame future_frame[j]
                value = value[s["fine.future_frame"].clamp(min=0)]
            x = value[mask].double()  # (n_patches, D)
            if name not in acc:
                acc[name] = [torch.zeros(x.shape[1], dtype=torch.float64), torch.zeros(x.shape[1], dtype=torch.float64)]
            acc[name][0] += x.sum(0)
            acc[name][1] += (x * x).sum(0)
    if count == 0:
        return None
    out: dict[str, torch.Tensor] = {}
    for name, (total, square) in acc.items():
        mean = total / count
        out[f"{name}_mean"] = mean.float()
        out[f"{name}_std"] = (square / count - mean * mean).clamp(min=0).sqrt().clamp(min=min_std).float()
    return out
