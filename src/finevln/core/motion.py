"""Motion helpers shared by datasets, training and policies (bottom layer).

Axes as in ``finevln.core.actions``: positions ``[x, y, z]`` with y up, heading
``(cos yaw, 0, -sin yaw)``; the agent frame has x forward and y to the left.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch


def relative_waypoints(positions: np.ndarray, yaws: np.ndarray, t: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """(dx, dy, dyaw) of frames t+1..t+C in the agent frame at t: ``(C, 3)`` float32 and mask
    ``(C,)``; zeros past the end (mask False), the action chunk of the
    trajectory head. Facing is ``(cos yaw, 0, -sin yaw)``; left is ``(-sin yaw, 0, -cos yaw)``."""
    positions, yaws = np.asarray(positions, np.float64), np.asarray(yaws, np.float64)
    idx = np.arange(t + 1, min(t + chunk, len(positions) - 1) + 1)
    out = np.zeros((chunk, 3), np.float32)
    mask = np.zeros(chunk, bool)
    d = positions[idx][:, [0, 2]] - positions[t, [0, 2]]
    c, s = math.cos(yaws[t]), math.sin(yaws[t])
    out[: len(idx), 0] = d @ np.array([c, -s])
    out[: len(idx), 1] = d @ np.array([-s, -c])
    out[: len(idx), 2] = np.arctan2(np.sin(yaws[idx] - yaws[t]), np.cos(yaws[idx] - yaws[t]))
    mask[: len(idx)] = True
    return out, mask


def waypoint_to_motion(trajectory: torch.Tensor, min_forward_m: float = 0.05) -> tuple[float, float]:
    """The waypoint controller: the first waypoint (dx, dy, dyaw) of a (C, 3) chunk becomes
    ``(forward_m, turn_rad)`` for ``NavEnv.move`` (turn first, then drive). A waypoint closer
    than ``min_forward_m`` is a turn in place by its dyaw; otherwise turn to face it and drive
    the straight-line distance. Replanning every step makes this a receding-horizon controller."""
    dx, dy, dyaw = (float(v) for v in trajectory[0])
    dist = math.hypot(dx, dy)
    if dist < min_forward_m:
        return 0.0, dyaw
    return dist, math.atan2(dy, dx)


def as_path(points: Any, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0:
        raise ValueError(f"{name} must be a non-empty (N, 3) array of [x, y, z] points, got shape {arr.shape}")
    return arr


def moved_points(path: Any) -> np.ndarray:
    """Keep a point only when it differs from the last kept one (VLN-CE's nDTW rule)."""
    p = as_path(path, "path")
    keep = np.ones(len(p), dtype=bool)
    last = p[0]
    for i in range(1, len(p)):
        if np.array_equal(p[i], last):
            keep[i] = False
        else:
            last = p[i]
    return p[keep]
