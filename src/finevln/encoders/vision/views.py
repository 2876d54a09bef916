"""Random views of the TRAINING houses for the vision tower's pretraining, and the cached
build: ``ensure_vision_tower(data_root)`` renders, pretrains and saves once, then reuses."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from finevln.encoders.vision.pretrain import PretrainConfig, cached_tower, data_hash, pretrain_tower, save_tower
from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig


def training_scene_ids(data_root: str | Path, split: str = "train") -> list[str]:
    """Scene ids of the training split's episodes (the only houses the tower may see)."""
    from finevln.datasets.reader import open_dataset

    dataset = open_dataset(data_root, split)
    scenes = sorted({e.scene_id for e in dataset.episodes})
    if not scenes:
        raise ValueError(f"{data_root}: the {split} split has no episodes, so no training houses to pretrain on")
    return scenes


def scene_keys(data_root: str | Path, scenes: list[str]) -> list[str]:
    """Scene id + content hash of its scene file: a regenerated house changes the data hash."""
    from finevln.datasets.scenes import scene_path

    keys = []
    for s in scenes:
        path = scene_path(data_root, s)
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12] if Path(path).is_file() else "missing"
        keys.append(f"{s}:{digest}")
    return keys


def _views_api():
    """``sample_random_views`` and ``SEMANTIC_CLASSES`` of the embedded benchmark."""
    try:
        from finevln.envs.miniworld.views import SEMANTIC_CLASSES, sample_random_views
    except ImportError:  # exported by finevln.envs.miniworld.views
        from finevln.envs.miniworld.views import SEMANTIC_CLASSES, sample_random_views
    return sample_random_views, SEMANTIC_CLASSES


def render_views(data_root: str | Path, scenes: list[str], num_views: int, seed: int,
                 image_size: int) -> dict[str, np.ndarray]:
    """``num_views`` frames at random poses spread over ``scenes``: rgb, metric depth, semantic ids."""
    from finevln.datasets.scenes import load_scene

    sample_random_views, _ = _views_api()

    per_scene = [num_views // len(scenes) + (1 if i < num_views % len(scenes) else 0) for i in range(len(scenes))]
    parts: dict[str, list[np.ndarray]] = {"rgb": [], "depth": [], "semantic": []}
    for i, (scene, n) in enumerate(zip(scenes, per_scene)):
        if n == 0:
            continue
        views = sample_random_views(load_scene(data_root, scene), n, seed * 100003 + i, image_size, image_size)
        for key in parts:
            parts[key].append(np.asarray(views[key]))
    return {k: np.concatenate(v, 0) for k, v in parts.items()}


def num_semantic_classes() -> int:
    return len(_views_api()[1])


def with_semantic_classes(tower_cfg: VisionTowerConfig) -> VisionTowerConfig:
    """``tower_cfg`` with the embedded benchmark's number of semantic classes (what it is
    pretrained to predict, and so part of its key)."""
    n = num_semantic_classes()
    return tower_cfg if tower_cfg.num_classes == n else replace(tower_cfg, num_classes=n)


def tower_key(data_root: str | Path, scenes: list[str], tower_cfg: VisionTowerConfig, cfg: PretrainConfig) -> str:
    """The cache key (data hash) of the tower pretrained on ``scenes`` of ``data_root``."""
    return data_hash(scene_keys(data_root, scenes), with_semantic_classes(tower_cfg), cfg)


def ensure_vision_tower(
    data_root: str | Path,
    out_dir: str | Path | None = None,
    tower_cfg: VisionTowerConfig | None = None,
    cfg: PretrainConfig | None = None,
    *,
    force: bool = False,
    log: Callable[[str], None] = print,
    progress: Callable[[int, int, float], None] | None = None,
) -> tuple[VisionTower, dict[str, Any]]:
    """The cached tower for ``data_root`` (``<data_root>/vision_tower`` by default), built on the
    first call: renders training-house views, pretrains, writes safetensors + metadata."""
    from finevln.encoders.vision.tower import TOWER_META

    import json

    out_dir = Path(out_dir) if out_dir else Path(data_root) / "vision_tower"
    cfg = cfg or PretrainConfig()
    tower_cfg = with_semantic_classes(tower_cfg or VisionTowerConfig())
    scenes = training_scene_ids(data_root)
    key = tower_key(data_root, scenes, tower_cfg, cfg)
    if not force:
        tower = cached_tower(out_dir, key, log)
        if tower is not None:
            log(f"vision tower: reusing {out_dir} (data hash {key})")
            return tower, json.loads((out_dir / TOWER_META).read_text())
        from finevln.core.shipped import install_shipped

        if install_shipped("vision_tower", key, out_dir, log=log):  # the embedded default's, built by the same code
            tower = cached_tower(out_dir, key)
            if tower is not None:
                return tower, json.loads((out_dir / TOWER_META).read_text())
    log(f"vision tower: rendering {cfg.num_views} + {cfg.val_views} views of {len(scenes)} training houses")
    train_views = render_views(data_root, scenes, cfg.num_views, cfg.seed, tower_cfg.image_size)
    val_views = render_views(data_root, scenes, cfg.val_views, cfg.seed + 1, tower_cfg.image_size) if cfg.val_views else None
    log(f"vision tower: pretraining ({cfg.epochs} epochs, batch {cfg.batch_size})")
    tower, metrics = pretrain_tower(train_views, val_views, tower_cfg, cfg, progress=progress)
    from finevln.core.config import to_dict

    semantic_classes = _views_api()[1]
    meta = {"data_hash": key, "data_root": str(data_root), "scenes": scenes, "pretrain": to_dict(cfg),
            "semantic_classes": list(semantic_classes), "metrics": metrics}
    save_tower(tower, out_dir, meta)
    tower = cached_tower(out_dir, key)
    assert tower is not None
    return tower, json.loads((out_dir / TOWER_META).read_text())


class TqdmProgress:
    """A ``progress(step, total, loss)`` callback for ``ensure_vision_tower`` drawing a tqdm bar."""

    def __init__(self, desc: str = "pretrain vision tower") -> None:
        self.desc = desc
        self.bar: Any = None

    def __call__(self, step: int, total: int, loss: float) -> None:
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=self.desc, dynamic_ncols=True)
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{loss:.3f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

