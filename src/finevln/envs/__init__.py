"""Navigation environments: the ``NavEnv`` protocol (``base``) and the embedded benchmark,
procedural MiniWorld houses built from JSON scene specs (``scene``, ``houses``,
``miniworld_env``), its shortest-path expert and instruction generator, random views for the
vision tower and top-down drawing.

Importing this package does not start OpenGL; the first env does.
"""

from __future__ import annotations

import json
from pathlib import Path

from finevln.envs.base import Action, NavEnv, Observation
from finevln.envs.miniworld_env import EnvConfig, EnvState, MiniWorldNavEnv, camera_intrinsics, camera_pose, make_env
from finevln.envs.scene import SceneSpec, load_scene, save_scene
from finevln.envs.topdown import draw_topdown
from finevln.envs.views import NUM_SEMANTIC_CLASSES, SEMANTIC_CLASSES, sample_random_views

# The embedded houses' success threshold (README, "Benchmark"): rooms are 3.6-5.6 m wide, so
# VLN-CE's 3.0 m would accept stopping almost anywhere in the goal's room or the next one.
EMBEDDED_SUCCESS_DISTANCE = 1.5
VLNCE_SUCCESS_DISTANCE = 3.0  # R2R-CE / RxR-CE


def default_success_distance(data_root: str | Path) -> float:
    """The threshold a data root was made for: ``dataset.json``'s ``success_distance`` (the
    generator writes it), else VLN-CE's 3.0 m."""
    meta = Path(data_root) / "dataset.json"
    if meta.exists():
        try:
            return float(json.loads(meta.read_text())["success_distance"])
        except (KeyError, ValueError, TypeError) as e:
            raise ValueError(f"{meta}: no valid 'success_distance' ({e})") from e
    return VLNCE_SUCCESS_DISTANCE


__all__ = [
    "Action",
    "EMBEDDED_SUCCESS_DISTANCE",
    "EnvConfig",
    "EnvState",
    "NUM_SEMANTIC_CLASSES",
    "SEMANTIC_CLASSES",
    "MiniWorldNavEnv",
    "NavEnv",
    "Observation",
    "SceneSpec",
    "VLNCE_SUCCESS_DISTANCE",
    "camera_intrinsics",
    "camera_pose",
    "default_success_distance",
    "draw_topdown",
    "load_scene",
    "make_env",
    "sample_random_views",
    "save_scene",
]
