"""VLN-CE metrics as VLN-CE / habitat-lab compute them (docs/formats.md), as pure functions.

d is the geodesic distance to the goal; ``success_distance`` (d_th) is 3.0 m on R2R-CE and
``finevln.envs.miniworld.EMBEDDED_SUCCESS_DISTANCE`` on the embedded houses.

- NE: d at the end of the episode.
- SR: the agent called STOP and d < d_th (strict).
- OS: d < d_th at any step.
- SPL: SR * d0 / max(d0, L), d0 the geodesic start-to-goal distance, L the summed Euclidean
  displacement of the agent.
- nDTW: exp(-DTW(P, R) / (|R| * d_th)) with 3-D Euclidean point distance; an agent point is
  appended to P only when the position changed (turns add nothing). Exact DTW by default
  (InternNav's choice); ``exact_dtw=False`` uses fastdtw as VLN-CE does (approximate).
- sDTW: SR * nDTW.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import numpy as np

from finevln.core.motion import as_path, moved_points

METRIC_KEYS = ("NE", "OS", "SR", "SPL", "nDTW", "sDTW", "path_length")


def path_length(path: Any) -> float:
    """Summed Euclidean displacement between consecutive points."""
    p = as_path(path, "path")
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def dtw_exact(a: Any, b: Any) -> float:
    """Exact dynamic time warping cost with Euclidean point distance (anti-diagonal DP)."""
    a, b = as_path(a, "a"), as_path(b, "b")
    n, m = len(a), len(b)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for k in range(2, n + m + 1):  # cells with i + j = k (1-based)
        i = np.arange(max(1, k - m), min(n, k - 1) + 1)
        j = k - i
        prev = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])
        acc[i, j] = cost[i - 1, j - 1] + prev
    return float(acc[n, m])


def dtw_fast(a: Any, b: Any, radius: int = 1) -> float:
    """fastdtw's approximation (VLN-CE's default); needs ``pip install fastdtw``."""
    try:
        from fastdtw import fastdtw
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("exact_dtw=False needs the fastdtw package (pip install 'finevln[fastdtw]')") from e
    from scipy.spatial.distance import euclidean

    distance, _ = fastdtw(as_path(a, "a"), as_path(b, "b"), radius=radius, dist=euclidean)
    return float(distance)


def ndtw(agent_path: Any, reference_path: Any, success_distance: float = 3.0, exact_dtw: bool = True) -> float:
    """Normalised DTW of the agent path (moved points only) against the reference."""
    if success_distance <= 0:
        raise ValueError(f"success_distance must be > 0, got {success_distance}")
    p = moved_points(agent_path)
    r = as_path(reference_path, "reference_path")
    d = dtw_exact(p, r) if exact_dtw else dtw_fast(p, r)
    return float(math.exp(-d / (len(r) * success_distance)))


def spl(success: float, start_distance: float, length: float) -> float:
    """SR * d0 / max(d0, L); an episode that starts on the goal and never moves scores SR."""
    denom = max(start_distance, length)
    return float(success) if denom <= 0 else float(success) * start_distance / denom


def episode_metrics(
    agent_path: Any,
    distances_to_goal: Sequence[float],
    reference_path: Any,
    start_distance: float,
    called_stop: bool,
    success_distance: float = 3.0,
    exact_dtw: bool = True,
) -> dict[str, float]:
    """All VLN-CE metrics of one episode.

    agent_path: (T, 3) agent positions, one per step from the start (repeats allowed);
    distances_to_goal: (T,) geodesic distance to the goal at those steps;
    reference_path: (R, 3) the path nDTW compares against (VLN-CE's gt ``locations``);
    start_distance: d0, the geodesic start-to-goal distance;
    called_stop: whether the agent ended the episode with STOP (SR needs it).
    """
    if success_distance <= 0:
        raise ValueError(f"success_distance must be > 0, got {success_distance}")
    path = as_path(agent_path, "agent_path")
    d = np.asarray(distances_to_goal, dtype=np.float64).reshape(-1)
    if len(d) == 0:
        raise ValueError("distances_to_goal is empty")
    ne = float(d[-1])
    success = 1.0 if (called_stop and ne < success_distance) else 0.0
    length = path_length(path)
    n = ndtw(path, reference_path, success_distance, exact_dtw)
    return {
        "NE": ne,
        "OS": 1.0 if bool(np.any(d < success_distance)) else 0.0,
        "SR": success,
        "SPL": spl(success, float(start_distance), length),
        "nDTW": n,
        "sDTW": success * n,
        "path_length": length,
    }


def aggregate(rows: Iterable[dict[str, float]], keys: Sequence[str] = METRIC_KEYS) -> dict[str, float]:
    """Mean of each metric over episodes, plus ``episodes`` (the count)."""
    rows = list(rows)
    out: dict[str, float] = {"episodes": float(len(rows))}
    for k in keys:
        vals = [float(r[k]) for r in rows if k in r]
        out[k] = float(np.mean(vals)) if vals else math.nan
    return out
