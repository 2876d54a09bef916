"""Landmark boxes from Habitat's semantic sensor, by Matterport3D category name.

The semantic sensor gives a (H, W) map of object instance ids; the scene's
``semantic_scene.objects[i]`` carries the instance id (``semantic_id`` in habitat-sim 0.3,
else the last ``_`` field of ``id``, as habitat-lab's ObjectNav code reads MP3D) and its
category (``category.name()``). finevln's entities in a Habitat scene are its categories (what an
instruction names: "the chair", "the sofa"), one id per category name in sorted order; a
category's box in a frame is that of its largest visible instance (what a detector asked for
"chair" would return first).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np


@dataclass(frozen=True)
class CategoryTable:
    """Instance id -> category index lookup of one scene."""

    names: tuple[str, ...]  # category index -> name (entity id = index)
    lookup: np.ndarray  # (max_instance + 1,) int64, -1 where the instance has no kept category

    @property
    def entity_ids(self) -> np.ndarray:
        return np.arange(len(self.names), dtype=np.int64)

    def entity_names(self) -> dict[int, str]:
        return {i: n for i, n in enumerate(self.names)}


def normalise_category(name: str) -> str:
    return " ".join(str(name).strip().lower().replace("_", " ").split())


def category_table(instances: Iterable[tuple[int, str]], ignore: Iterable[str] = ()) -> CategoryTable:
    """From (instance id, category name) pairs; ``ignore``d categories (walls, floors, void)
    and negative ids are dropped."""
    skip = {normalise_category(c) for c in ignore}
    pairs = [(int(i), normalise_category(n)) for i, n in instances]
    pairs = [(i, n) for i, n in pairs if i >= 0 and n not in skip]
    names = tuple(sorted({n for _, n in pairs}))
    index = {n: k for k, n in enumerate(names)}
    lookup = np.full(max((i for i, _ in pairs), default=-1) + 1, -1, dtype=np.int64)
    for i, n in pairs:
        lookup[i] = index[n]
    return CategoryTable(names, lookup)


def scene_instances(semantic_scene: Any) -> list[tuple[int, str]]:
    """(instance id, category name) of every object of a habitat-sim ``SemanticScene``."""
    out = []
    for obj in getattr(semantic_scene, "objects", None) or ():
        if obj is None or getattr(obj, "category", None) is None:
            continue
        sid = getattr(obj, "semantic_id", None)
        if sid is None:
            try:
                sid = int(str(obj.id).split("_")[-1])
            except ValueError:
                continue
        out.append((int(sid), str(obj.category.name())))
    return out


def boxes_by_category(mask: np.ndarray, table: CategoryTable, min_pixels: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per category: pixel xyxy (exclusive max) of its largest instance in ``mask`` and whether
    that instance has at least ``min_pixels`` pixels; zeros where not visible."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"semantic mask must be (H, W), got shape {mask.shape}")
    num = len(table.names)
    boxes = np.zeros((num, 4), dtype=np.float32)
    visible = np.zeros(num, dtype=bool)
    if num == 0:
        return boxes, visible
    ids = mask.astype(np.int64).ravel()
    inside = (ids >= 0) & (ids < len(table.lookup))
    cat = np.full(ids.shape, -1, dtype=np.int64)
    cat[inside] = table.lookup[ids[inside]]
    keep = np.nonzero(cat >= 0)[0]
    if len(keep) == 0:
        return boxes, visible
    inst_ids, counts = np.unique(ids[keep], return_counts=True)
    best: dict[int, tuple[int, int]] = {}  # category -> (pixels, instance)
    for inst, n in zip(inst_ids, counts):
        c = int(table.lookup[inst])
        if c not in best or n > best[c][0]:
            best[c] = (int(n), int(inst))
    width = mask.shape[1]
    for c, (n, inst) in best.items():
        if n < min_pixels:
            continue
        flat = keep[ids[keep] == inst]
        rows, cols = flat // width, flat % width
        boxes[c] = (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
        visible[c] = True
    return boxes, visible
