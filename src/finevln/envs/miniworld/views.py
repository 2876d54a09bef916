"""Random views of a house for pretraining the vision tower: RGB, metric depth and a per-pixel
semantic class map, from the same occlusion-exact id pass that gives the landmark boxes.

Classes (``SEMANTIC_CLASSES``): 0 floor, 1 wall, 2 ceiling, then one class per entity
category in ``finevln.datasets.scenes.CATEGORIES`` order (3 box, 4 ball, 5 barrel, 6 cone,
7 duckie, 8 medkit, 9 office_chair, 10 office_desk, 11 plant). The rare pixel where nothing
was drawn (a seam between wall quads) counts as wall. ``instance`` gives the entity id per
pixel (-1 elsewhere).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from finevln.envs.miniworld.render_ids import ID_CEILING, ID_ENTITY0, ID_FLOOR, ID_NONE, ID_WALL
from finevln.datasets.scenes import CATEGORIES, SceneSpec

SEMANTIC_CLASSES: tuple[str, ...] = ("floor", "wall", "ceiling") + tuple(CATEGORIES)
NUM_SEMANTIC_CLASSES = len(SEMANTIC_CLASSES)
_ENVS: dict[tuple[int, int], Any] = {}


def shared_renderer(width: int, height: int) -> Any:
    """One renderer per resolution and process (reused across calls)."""
    from finevln.envs.miniworld.env import EnvConfig, MiniWorldNavEnv

    if (width, height) not in _ENVS:
        _ENVS[(width, height)] = MiniWorldNavEnv(EnvConfig(width=width, height=height))
    return _ENVS[(width, height)]


def semantic_from_ids(ids: np.ndarray, categories: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(semantic class map, entity index map) from an id render; ``categories[k]`` is the
    category of the env's k-th entity."""
    lut = np.full(ID_ENTITY0 + len(categories), SEMANTIC_CLASSES.index("wall"), dtype=np.int64)
    lut[ID_NONE] = SEMANTIC_CLASSES.index("wall")
    lut[ID_FLOOR] = SEMANTIC_CLASSES.index("floor")
    lut[ID_WALL] = SEMANTIC_CLASSES.index("wall")
    lut[ID_CEILING] = SEMANTIC_CLASSES.index("ceiling")
    for k, cat in enumerate(categories):
        lut[ID_ENTITY0 + k] = SEMANTIC_CLASSES.index(cat)
    safe = np.clip(ids, 0, len(lut) - 1)
    index = np.where(ids >= ID_ENTITY0, ids - ID_ENTITY0, -1)
    return lut[safe], index


def sample_random_views(scene_spec: SceneSpec, n: int, seed: int, width: int = 96, height: int = 96) -> dict[str, np.ndarray]:
    """``n`` views at random free poses (uniform over free floor, uniform yaw).

    Returns rgb (n, H, W, 3) uint8, depth (n, H, W) float32 metres, semantic (n, H, W) int64,
    instance (n, H, W) int64 entity id or -1, positions (n, 3), yaws (n,).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if width <= 0 or height <= 0:
        raise ValueError(f"resolution must be > 0, got {width} x {height}")
    env = shared_renderer(width, height)
    env.load_scene(scene_spec)
    cells = env.grid(margin=0.05).free_cells()
    if len(cells) == 0:
        raise ValueError(f"scene {scene_spec.scene_id}: no free floor to place views on")
    rng = np.random.default_rng(seed)
    ents = sorted(scene_spec.entities, key=lambda e: e.entity_id)
    categories = [e.category for e in ents]
    ent_ids = np.array([e.entity_id for e in ents] + [-1], dtype=np.int64)
    out = {
        "rgb": np.zeros((n, height, width, 3), np.uint8),
        "depth": np.zeros((n, height, width), np.float32),
        "semantic": np.zeros((n, height, width), np.int64),
        "instance": np.zeros((n, height, width), np.int64),
        "positions": np.zeros((n, 3), np.float64),
        "yaws": np.zeros(n, np.float64),
    }
    res = env.grid(margin=0.05).resolution
    for i in range(n):
        c = cells[int(rng.integers(len(cells)))] + rng.uniform(-res / 2, res / 2, size=2)
        yaw = float(rng.uniform(-math.pi, math.pi))
        obs = env.set_pose(np.array([c[0], 0.0, c[1]]), yaw)
        sem, idx = semantic_from_ids(env.render_ids(), categories)
        out["rgb"][i], out["depth"][i], out["semantic"][i] = obs.rgb, obs.depth, sem
        out["instance"][i] = ent_ids[idx]  # idx -1 picks the trailing -1
        out["positions"][i], out["yaws"][i] = obs.position, yaw
    return out
