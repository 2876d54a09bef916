"""Demonstration budgets: nested subsets D30 within D70 within D100 of the training episodes.

As the paper: only the VLN fine-tuning set is subsampled (backbone pretraining is unchanged),
baseline and FINE use the identical subset and the same number of epochs, so smaller budgets
get fewer optimizer updates. The subsets are uniform with seed 42 and stratified by scene:
each scene's episodes are put in one seeded random order and every budget takes a prefix of
that order of length max(1, round(f * n_scene)). Prefixes of one order make the budgets
nested; the minimum of one keeps every training scene present at every budget.

The split file (``budgets_<split>.json``) is written next to the data so runs can cite it,
and carries a hash of the episode list so a changed data set is detected, not silently reused.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from finevln.core.io import atomic_write_json, read_json

DEFAULT_BUDGETS: dict[str, float] = {"D30": 0.3, "D70": 0.7, "D100": 1.0}
DEFAULT_SEED = 42


def budget_file(data_root: str | Path, split: str = "train") -> Path:
    return Path(data_root) / f"budgets_{split}.json"


def episode_list_hash(pairs: Iterable[tuple[str, str]]) -> str:
    blob = json.dumps(sorted([list(p) for p in pairs]))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def make_budgets(
    episodes: Sequence[tuple[str, str]],
    fractions: dict[str, float] | None = None,
    seed: int = DEFAULT_SEED,
) -> dict:
    """episodes: (episode_id, scene_id) pairs -> the budget record (see the module docstring)."""
    fractions = dict(DEFAULT_BUDGETS if fractions is None else fractions)
    if not episodes:
        raise ValueError("no training episodes to draw budgets from")
    for name, f in fractions.items():
        if not 0.0 < f <= 1.0:
            raise ValueError(f"budget {name}: fraction must be in (0, 1], got {f}")
    ids = [e for e, _ in episodes]
    if len(set(ids)) != len(ids):
        dup = sorted({e for e in ids if ids.count(e) > 1})[:5]
        raise ValueError(f"duplicate episode ids in the training split: {dup}")
    by_scene: dict[str, list[str]] = defaultdict(list)
    for episode_id, scene_id in episodes:
        by_scene[scene_id].append(episode_id)
    rng = np.random.default_rng(seed)
    order = {}
    for scene in sorted(by_scene):  # sorted: the draw does not depend on the listing order
        members = sorted(by_scene[scene])
        order[scene] = [members[i] for i in rng.permutation(len(members))]
    budgets = {}
    for name, f in sorted(fractions.items(), key=lambda kv: kv[1]):
        chosen = []
        for scene in sorted(order):
            n = len(order[scene])
            k = min(n, max(1, math.floor(f * n + 0.5)))
            chosen.extend(order[scene][:k])
        budgets[name] = {"fraction": f, "episodes": sorted(chosen), "count": len(chosen)}
    return {
        "seed": seed,
        "method": "per-scene seeded permutation; budget = prefix of max(1, round(f * n_scene)) per scene",
        "num_episodes": len(ids),
        "num_scenes": len(by_scene),
        "episode_hash": episode_list_hash(episodes),
        "budgets": budgets,
    }


def ensure_budgets(data_root: str | Path, episodes: Sequence[tuple[str, str]], split: str = "train",
                   fractions: dict[str, float] | None = None, seed: int = DEFAULT_SEED) -> dict:
    """Write the split file if missing; if present, check it was drawn from these episodes."""
    path = budget_file(data_root, split)
    if path.exists():
        record = read_json(path)
        if record.get("episode_hash") != episode_list_hash(episodes):
            raise ValueError(f"{path}: drawn from a different set of {split} episodes "
                             f"({record.get('num_episodes')} then, {len(episodes)} now); delete it to redraw")
        wanted = dict(DEFAULT_BUDGETS if fractions is None else fractions)
        have = {k: v["fraction"] for k, v in record["budgets"].items()}
        if record.get("seed") != seed or any(have.get(k) != v for k, v in wanted.items()):
            raise ValueError(f"{path}: has seed {record.get('seed')} and budgets {have}, asked for seed {seed} "
                             f"and {wanted}; delete it to redraw")
        return record
    record = make_budgets(episodes, fractions, seed)
    record["split"] = split
    atomic_write_json(path, record)
    return record


def load_budget(data_root: str | Path, name: str, split: str = "train") -> list[str]:
    """Episode ids of budget ``name`` (e.g. "D70") from the split file next to the data."""
    path = budget_file(data_root, split)
    record = read_json(path)
    if name not in record.get("budgets", {}):
        raise ValueError(f"{path}: no budget {name!r}; known budgets: {', '.join(record.get('budgets', {}))}")
    return list(record["budgets"][name]["episodes"])
