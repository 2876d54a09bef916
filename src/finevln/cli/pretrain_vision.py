"""``finevln pretrain-vision --data DIR``: pretrain the frozen vision tower on random views of
the training houses (per-patch semantic class and log depth from the simulator's labels),
once. Later runs with the same houses and settings reuse ``DIR/vision_tower``."""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
import json
import sys

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="data directory written by finevln generate")
    parser.add_argument("--out", default=None, help="output directory (default: DATA/vision_tower)")
    parser.add_argument("--views", type=positive_int, default=None, help="training views, >= 1 (default 3000)")
    parser.add_argument("--val-views", type=positive_int, default=None, help="held-out views for the accuracy, >= 1 (default 300)")
    parser.add_argument("--epochs", type=positive_int, default=None, help=">= 1")
    parser.add_argument("--batch-size", type=positive_int, default=None, help=">= 1")
    parser.add_argument("--seed", type=count, default=None, help=">= 0")
    parser.add_argument("--width", type=positive_int, default=None, help="tower width Df, >= 1 (default 128)")
    parser.add_argument("--depth", type=positive_int, default=None, help="transformer layers, >= 1 (default 4)")
    parser.add_argument("--force", action="store_true", help="retrain even if a matching tower is cached")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from finevln.encoders.vision.pretrain import PretrainConfig
    from finevln.encoders.vision.tower import VisionTowerConfig
    from finevln.encoders.vision.views import TqdmProgress, ensure_vision_tower

    cfg = PretrainConfig()
    changes = {k: v for k, v in (("num_views", args.views), ("val_views", args.val_views), ("epochs", args.epochs),
                                 ("batch_size", args.batch_size), ("seed", args.seed)) if v is not None}
    cfg = replace(cfg, **changes)
    tower_cfg = VisionTowerConfig()
    tower_changes = {k: v for k, v in (("width", args.width), ("depth", args.depth)) if v is not None}
    tower_cfg = replace(tower_cfg, **tower_changes)
    progress = TqdmProgress("pretrain vision")
    try:
        _tower, meta = ensure_vision_tower(args.data, args.out, tower_cfg, cfg, force=args.force,
                                           log=lambda m: print(m, file=sys.stderr), progress=progress)
    finally:
        progress.close()
    print(json.dumps({"out": str(args.out or f"{args.data}/vision_tower"), "data_hash": meta["data_hash"],
                      "metrics": meta.get("metrics", {})}, indent=2))
    return 0
