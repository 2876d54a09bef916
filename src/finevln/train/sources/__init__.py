"""Data sources for training, chosen by name through ``DATA_SOURCES`` (one table):

- ``"store"``: the prepared store written by ``finevln prepare`` (future supervision from
  the real pipeline: parsed landmarks, detections, teachers, counterfactuals);
- ``"demonstrations"``: an in-memory dataset built straight from a demonstrations directory
  and the frozen vision tower (ground-truth landmarks, simulator boxes, depth geometry, no
  counterfactuals): for quick runs before a store exists;
- ``"synthetic"``: a synthetic task for trainer tests and benchmarks.

Each builder takes the experiment config and returns (train, validation or None).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    from finevln.train.sources.base import NavDataset


def _synthetic(cfg: Any) -> tuple["NavDataset", "NavDataset | None"]:
    from finevln.train.sources.base import SyntheticDataset

    s = cfg.data.synthetic
    kw = dict(num_slots=cfg.fine.num_slots, history_frames=cfg.backbone.vlm.history_frames, chunk=cfg.chunk,
              future_offset=cfg.data.future_offset)
    train = SyntheticDataset(s, **kw)
    val = SyntheticDataset(replace(s, seed=s.seed + 1, num_episodes=max(2, s.num_episodes // 4)), **kw) \
        if cfg.data.val_split else None
    return train, val


def _demonstrations(cfg: Any) -> tuple["NavDataset", "NavDataset | None"]:
    from finevln.train.sources.demos import build_demonstration_datasets

    return build_demonstration_datasets(cfg)


def _store(cfg: Any) -> tuple["NavDataset", "NavDataset | None"]:
    from finevln.train.sources.demos import build_store_datasets

    return build_store_datasets(cfg)


DATA_SOURCES: dict[str, Callable[[Any], tuple]] = {
    "store": _store,
    "demonstrations": _demonstrations,
    "synthetic": _synthetic,
}


def build_datasets(cfg: Any) -> tuple["NavDataset", "NavDataset | None"]:
    if cfg.data.source not in DATA_SOURCES:
        raise ValueError(f"unknown data source {cfg.data.source!r}; known: {', '.join(DATA_SOURCES)}")
    return DATA_SOURCES[cfg.data.source](cfg)
