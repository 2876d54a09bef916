"""The chain every experiment stands on, each step cached and resumable:

generate (houses, episodes, expert demonstrations) -> pretrain the frozen vision tower on the
training houses -> draw the nested budgets -> prepare the store of future supervision for
the training and validation splits.

``ensure_pipeline(data_root)`` runs whatever is missing and reuses the rest, so ``finevln
demo`` and ``finevln reproduce --prepare`` share one code path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

STORE_SPLITS = ("train", "val_seen")

# The embedded default that `finevln demo` and the committed results use: sized so that the
# whole chain (generate, vision tower, prepare, two trainings, two evaluations) runs in about
# 20 minutes on 2 CPU cores. `finevln generate` without overrides makes the larger default
# (24 train houses x 20 episodes) for users with more time.
DEMO_DATA = (
    "train_houses=12", "train_episodes_per_house=10", "val_seen_episodes=20",
    "val_unseen_houses=4", "val_unseen_episodes_per_house=10",
)


@dataclass(frozen=True)
class PipelineResult:
    data_root: Path
    store: Path
    tower: Path
    budgets: Path
    seconds: dict[str, float]


def ensure_data(data_root: str | Path, overrides: list[str] | None = None, workers: int = 2,
                log: Callable[[str], None] = print) -> None:
    """Generate the embedded benchmark into ``data_root`` (a rerun skips finished episodes)."""
    from finevln.config import apply_overrides, from_dict, to_dict
    from finevln.data.generate import GenerateConfig, generate_dataset

    raw = apply_overrides(to_dict(GenerateConfig()), [f"workers={workers}", *(overrides or [])])
    summary = generate_dataset(data_root, from_dict(GenerateConfig, raw, "generate"), progress=True)
    for split, s in summary["splits"].items():
        log(f"data {split}: {s['episodes']} episodes in {s['scenes']} houses, {s['frames']} frames, "
            f"{100 * s['share_not_visible_at_start']:.0f}% of instruction landmarks not visible at t=0")


def ensure_store(data_root: str | Path, store: str | Path, splits: tuple[str, ...] = STORE_SPLITS,
                 parser: str = "rules", log: Callable[[str], None] = print) -> None:
    """Prepare each split (resumable: finished episodes are kept, the rest is done)."""
    from finevln.config import apply_overrides, from_dict
    from finevln.data.prepare import PrepareConfig, build_components, prepare_split
    from finevln.data.reader import open_dataset
    from finevln.data.store import SplitStore

    store = Path(store)
    raw: dict[str, Any] = {"parser": {"name": parser}}
    if parser != "gt":
        raw = apply_overrides(raw, [f"parser.cache={store / 'parse_cache.jsonl'}"])
    config = from_dict(PrepareConfig, raw, "prepare")
    comps = None
    for split in splits:
        dataset = open_dataset(data_root, split)
        split_store = SplitStore(store, split)
        if split_store.manifest_path.exists() and all(split_store.is_done(e.episode_id) for e in dataset.episodes):
            log(f"prepared store: reusing {store / split}")
            continue
        if comps is None:
            comps = build_components(config, data_root)
        report = prepare_split(dataset, store, split, config, comps, data_root=data_root)
        log(f"prepared {split}: {report.prepared} episodes, {report.frames} frames; skipped {report.skipped or 'none'}")


def ensure_pipeline(data_root: str | Path = "data/embedded", *, generate_overrides: list[str] | None = DEMO_DATA,
                    store: str | Path | None = None, parser: str = "rules", workers: int = 2,
                    log: Callable[[str], None] = print) -> PipelineResult:
    from finevln.data.budgets import budget_file, ensure_budgets
    from finevln.data.reader import open_dataset
    from finevln.vision.views import TqdmProgress, ensure_vision_tower

    data_root = Path(data_root)
    store = Path(store) if store else data_root / "prepared"
    seconds: dict[str, float] = {}

    t = time.time()
    ensure_data(data_root, list(generate_overrides or ()), workers=workers, log=log)
    seconds["generate"] = time.time() - t

    t = time.time()
    progress = TqdmProgress()
    try:
        ensure_vision_tower(data_root, log=log, progress=progress)
    finally:
        progress.close()
    seconds["vision_tower"] = time.time() - t

    train = open_dataset(data_root, "train")
    ensure_budgets(data_root, [(e.episode_id, e.scene_id) for e in train.episodes])

    t = time.time()
    ensure_store(data_root, store, parser=parser, log=log)
    seconds["prepare"] = time.time() - t
    return PipelineResult(data_root, store, data_root / "vision_tower", budget_file(data_root), seconds)
