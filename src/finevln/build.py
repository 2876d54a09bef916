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

# Generation overrides of the embedded default: none, `GenerateConfig()` is the default that
# `finevln demo` and the committed results use (60 houses x 12 episodes, 2-3 rooms, routes
# through 1-2 landmarks). Pass overrides for another size, e.g. ("train_houses=12",).
DEMO_DATA: tuple[str, ...] = ()


@dataclass(frozen=True)
class PipelineResult:
    data_root: Path
    store: Path
    tower: Path
    budgets: Path
    seconds: dict[str, float]


def ensure_data(data_root: str | Path, overrides: list[str] | None = None, workers: int = 2,
                log: Callable[[str], None] = print, preset: str = "embedded") -> None:
    """Generate the embedded benchmark into ``data_root`` (a rerun skips finished episodes);
    ``preset="tiny"`` starts from ``GenerateConfig.tiny()`` (seconds, for smoke runs),
    ``preset="one_room"`` from ``GenerateConfig.one_room()`` (the easier single-room variant)."""
    from finevln.core.config import apply_overrides, from_dict, to_dict
    from finevln.envs.miniworld.generate import PRESETS, GenerateConfig, generate_dataset

    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; known: {', '.join(PRESETS)}")
    start = PRESETS[preset]()
    raw = apply_overrides(to_dict(start), [f"workers={workers}", *(overrides or [])])
    summary = generate_dataset(data_root, from_dict(GenerateConfig, raw, "generate"), progress=True)
    for split, s in summary["splits"].items():
        log(f"data {split}: {s['episodes']} episodes in {s['scenes']} houses, {s['frames']} frames, "
            f"{100 * s['share_not_visible_at_start']:.0f}% of instruction landmarks not visible at t=0")


def _prepare_shard(data_root: str, store: str, split: str, raw: dict, shard: tuple[int, int], progress: bool) -> dict:
    import torch

    from finevln.core.config import from_dict
    from finevln.prepare.pipeline import PrepareConfig, build_components, prepare_split
    from finevln.datasets.reader import open_dataset

    torch.set_num_threads(1)
    config = from_dict(PrepareConfig, raw, "prepare")
    report = prepare_split(open_dataset(data_root, split), store, split, config, build_components(config, data_root),
                           data_root=data_root, shard=shard, progress=progress)
    return {"prepared": report.prepared, "frames": report.frames, "skipped": dict(report.skipped),
            "rebuilt": len(report.rebuilt)}


def ensure_store(data_root: str | Path, store: str | Path, splits: tuple[str, ...] = STORE_SPLITS,
                 parser: str = "rules", log: Callable[[str], None] = print, workers: int = 1) -> None:
    """Prepare each split (resumable: finished episodes are kept, the rest is done); with
    ``workers`` > 1, that many shard processes side by side (one thread each; the progress bar
    follows shard 0, the last shard to finish writes the manifest). A split is reused only when
    every chunk matches the size and SHA-256 it was written with; the others are rebuilt."""
    from finevln.core.config import apply_overrides, from_dict, to_dict
    from finevln.prepare.pipeline import PrepareConfig
    from finevln.datasets.reader import open_dataset
    from finevln.prepare.store import SplitStore

    store = Path(store)
    raw: dict[str, Any] = {"parser": {"name": parser}}
    if parser != "gt":
        raw = apply_overrides(raw, [f"parser.cache={store / 'parse_cache.jsonl'}"])
    raw = to_dict(from_dict(PrepareConfig, raw, "prepare"))
    for split in splits:
        dataset = open_dataset(data_root, split)
        split_store = SplitStore(store, split)
        ids = [e.episode_id for e in dataset.episodes]
        if (split_store.manifest_path.exists() and all(split_store.is_done(e) for e in ids)
                and not split_store.untrusted_chunks(ids)):  # else prepare rebuilds those chunks
            log(f"prepared store: reusing {store / split}")
            continue
        n = max(1, min(workers, len(dataset.episodes)))
        if n == 1:
            reports = [_prepare_shard(str(data_root), str(store), split, raw, (0, 1), True)]
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            log(f"preparing {split} in {n} shard processes")
            with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_prepare_shard, str(data_root), str(store), split, raw, (i, n), i == 0)
                           for i in range(n)]
                reports = [f.result() for f in futures]
        skipped: dict[str, int] = {}
        for r in reports:
            for k, v in r["skipped"].items():
                skipped[k] = skipped.get(k, 0) + v
        rebuilt = sum(r["rebuilt"] for r in reports)
        log(f"prepared {split}: {sum(r['prepared'] for r in reports)} episodes"
            + (f" ({rebuilt} rebuilt: they differed from their record)" if rebuilt else "") + ", "
            f"{sum(r['frames'] for r in reports)} frames; skipped {skipped or 'none'}")


def ensure_pipeline(data_root: str | Path = "data/embedded", *, generate_overrides: list[str] | None = DEMO_DATA,
                    store: str | Path | None = None, parser: str = "rules", workers: int = 2,
                    log: Callable[[str], None] = print, preset: str = "embedded",
                    while_preparing: Callable[[], dict[str, float] | None] | None = None) -> PipelineResult:
    """``preset="tiny"``: a few 64 x 64 episodes and a small, briefly pretrained tower (a smoke
    run of the whole chain in about a minute; the numbers mean nothing). ``while_preparing``:
    work that needs the tower but not the store (the demo's grounding bank), run in this
    process while the store is prepared; the seconds it returns are added to ``seconds``."""
    from finevln.datasets.budgets import budget_file, ensure_budgets
    from finevln.datasets.reader import open_dataset
    from finevln.encoders.vision.views import TqdmProgress, ensure_vision_tower

    from finevln.envs.miniworld.generate import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; known: {', '.join(PRESETS)}")
    data_root = Path(data_root)
    store = Path(store) if store else data_root / "prepared"
    seconds: dict[str, float] = {}

    t = time.time()
    ensure_data(data_root, list(generate_overrides or ()), workers=workers, log=log, preset=preset)
    seconds["generate"] = time.time() - t

    t = time.time()
    progress = TqdmProgress()
    try:
        kw: dict[str, Any] = {}
        if preset == "tiny":
            from finevln.encoders.vision.pretrain import PretrainConfig
            from finevln.encoders.vision.tower import VisionTowerConfig

            kw = dict(tower_cfg=VisionTowerConfig(width=64, depth=2, heads=4, stem_channels=(16, 32)),
                      cfg=PretrainConfig(num_views=192, val_views=32, epochs=1, batch_size=32, warmup_steps=2))
        ensure_vision_tower(data_root, log=log, progress=progress, **kw)
    finally:
        progress.close()
    seconds["vision_tower"] = time.time() - t

    train = open_dataset(data_root, "train")
    ensure_budgets(data_root, [(e.episode_id, e.scene_id) for e in train.episodes])

    t = time.time()
    if while_preparing is None:
        ensure_store(data_root, store, parser=parser, log=log, workers=workers)
    else:  # the store's shard processes run while this process does other work with the tower
        import threading

        failed: list[BaseException] = []

        def prepare() -> None:
            try:
                ensure_store(data_root, store, parser=parser, log=log, workers=workers)
            except BaseException as e:  # re-raised below, in the caller's thread
                failed.append(e)

        worker = threading.Thread(target=prepare, name="prepare", daemon=True)
        worker.start()
        try:
            seconds.update(while_preparing() or {})
        finally:
            worker.join()
        if failed:
            raise failed[0]
    seconds["prepare"] = time.time() - t
    return PipelineResult(data_root, store, data_root / "vision_tower", budget_file(data_root), seconds)
