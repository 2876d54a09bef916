"""Top-down drawing of a house on a matplotlib axis: rooms, walls with their doorways,
entities (landmarks named), a reference path, the start pose, the goal and agent paths.

Orientation: x to the right, z downwards, so the agent facing yaw = 90 degrees (-z) points
up and a left turn turns counter-clockwise on the page, as in the first-person frames.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from finevln.envs.miniworld.grid import wall_segments
from finevln.datasets.scenes import SceneSpec

# marker colour per entity: MiniWorld's colours for boxes and balls, a fixed one otherwise
_COLOURS = {"red": "#e41a1c", "green": "#33a02c", "blue": "#1f4fd8", "purple": "#7030c0", "yellow": "#e6c800", "grey": "#666666"}
_CATEGORY_COLOURS = {"barrel": "#8c5a2b", "cone": "#ff7f00", "duckie": "#f0d000", "medkit": "#d62728",
                     "office_chair": "#444444", "office_desk": "#9e7b4f", "plant": "#2e8b57"}
_ROOM_FILLS = ("#f4f1ea", "#eaf1f4", "#f1eaf4", "#eef4ea", "#f4eaea")


def entity_colour(category: str, color: str | None) -> str:
    return _COLOURS.get(color or "", _CATEGORY_COLOURS.get(category, "#555555"))


def draw_topdown(
    ax: Any,
    scene: SceneSpec,
    reference_path: Sequence[Sequence[float]] | None = None,
    start: Sequence[float] | None = None,
    start_yaw: float | None = None,
    goal: Sequence[float] | None = None,
    success_distance: float | None = None,
    landmark_ids: Sequence[int] = (),
    agent_paths: dict[str, Sequence[Sequence[float]]] | None = None,
    markers: Sequence[tuple[Sequence[float], str]] = (),
    names: str = "landmarks",
) -> None:
    """Draw ``scene`` on ``ax``. Points are [x, y, z] (or [x, z]); ``landmark_ids`` are the
    route's landmarks in order (numbered); ``agent_paths`` maps a label to a path;
    ``markers`` are (point, label) pairs drawn as small numbered dots (e.g. frame positions);
    ``names``: "landmarks" (route landmarks), "all" or "none"."""
    from matplotlib.patches import Circle, Rectangle

    for r in scene.rooms:
        ax.add_patch(Rectangle((r.min_x, r.min_z), r.max_x - r.min_x, r.max_z - r.min_z,
                               facecolor=_ROOM_FILLS[r.room_id % len(_ROOM_FILLS)], edgecolor="none", zorder=0))
        ax.text(r.min_x + 0.15, r.min_z + 0.15, f"room {r.room_id}", fontsize=6, color="#999999", va="top", zorder=1)
    for (x0, z0), (x1, z1) in wall_segments(scene):
        ax.plot([x0, x1], [z0, z1], color="#222222", lw=2.0, solid_capstyle="butt", zorder=2)
    order = {int(e): k for k, e in enumerate(landmark_ids)}
    for e in scene.entities:
        x, _, z = e.position
        on_route = e.entity_id in order
        ax.add_patch(Circle((x, z), max(e.radius, 0.12), facecolor=entity_colour(e.category, e.color),
                            edgecolor="black" if on_route else "white", lw=1.5 if on_route else 0.5, zorder=4,
                            alpha=1.0 if on_route or e.role == "landmark" else 0.6))
        if names == "none":
            continue
        if on_route:
            ax.text(x + e.radius + 0.08, z, f"{order[e.entity_id] + 1}. {e.name}", fontsize=7, va="center", zorder=6,
                    fontweight="bold", bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8))
        elif names == "all":
            ax.text(x + e.radius + 0.06, z, e.name, fontsize=5.5, va="center", color="#555555", zorder=5)
    if reference_path is not None and len(reference_path):
        p = _xz(reference_path)
        ax.plot(p[:, 0], p[:, 1], color="0.15", ls="--", lw=1.8, alpha=0.8, zorder=3, label="reference path")
    for k, (label, path) in enumerate((agent_paths or {}).items()):
        p = _xz(path)
        ax.plot(p[:, 0], p[:, 1], lw=1.6, ls="--", zorder=3, label=label, color=f"C{(k + 1) % 10}")
    for point, label in markers:
        x, z = _xz([point])[0]
        ax.plot([x], [z], "o", ms=9, color="white", mec="#1f77b4", zorder=7)
        ax.text(x, z, label, fontsize=6, ha="center", va="center", zorder=8)
    if start is not None:
        sx, sz = _xz([start])[0]
        ax.plot([sx], [sz], marker="o", ms=8, color="#2ca02c", mec="black", zorder=7, label="start")
        if start_yaw is not None:
            ax.annotate("", xy=(sx + 0.7 * math.cos(start_yaw), sz - 0.7 * math.sin(start_yaw)), xytext=(sx, sz),
                        arrowprops=dict(arrowstyle="->", color="#2ca02c", lw=2), zorder=7)
    if goal is not None:
        gx, gz = _xz([goal])[0]
        ax.plot([gx], [gz], marker="*", ms=13, color="#d62728", mec="black", zorder=7, label="goal")
        if success_distance:
            ax.add_patch(Circle((gx, gz), success_distance, fill=False, ls=":", ec="#d62728", lw=1.2, zorder=3))
    min_x, max_x, min_z, max_z = scene.bounds
    ax.set_xlim(min_x - 0.3, max_x + 0.3)
    ax.set_ylim(max_z + 0.3, min_z - 0.3)  # z down: facing -z is "up" on the page
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")


def _xz(points: Sequence[Sequence[float]]) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p[:, [0, 2]] if p.shape[1] == 3 else p[:, :2]
