"""``finevln collect --env habitat --scenes DIR --episodes DIR --split train --out OUT``:
expert demonstrations from the simulator's shortest-path follower (VLN-CE's oracle), written in
finevln's layout (VLN-CE episode files + LeRobot v2.1 trajectories) so that ``finevln
prepare`` and ``finevln train`` read them unchanged. Sharded per scene over torchrun ranks
(``RANK`` / ``WORLD_SIZE``) and resumable: rerun the same command and it continues; the
split's episode files are written once every episode is done (by whichever rank finishes
last). The embedded benchmark has its own generator: ``finevln generate``."""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", default="habitat", help="environment (habitat; miniworld data comes from `finevln generate`)")
    parser.add_argument("--scenes", help="scene directory (habitat's data/scene_datasets, with mp3d/<scan>/)")
    parser.add_argument("--episodes", help="VLN-CE episode directory (e.g. R2R_VLNCE_v1-3_preprocessed)")
    parser.add_argument("--split", default="train", help="split to collect (RxR-CE: {split}_{role}, e.g. train_guide)")
    parser.add_argument("--out", required=True, help="data root to write (or resume)")
    parser.add_argument("--task", choices=["r2r", "rxr"], default="r2r")
    parser.add_argument("--expert", choices=["reference_path", "shortest_path"], default="reference_path",
                        help="follow the reference path waypoint by waypoint (default) or the shortest path to the goal")
    parser.add_argument("--limit", type=int, help="collect only the first N episodes (sorted by scene, id)")
    parser.add_argument("--rgb-format", choices=["jpg", "png"], default="jpg")
    parser.add_argument("--habitat-option", action="append", default=[], metavar="KEY=VALUE",
                        help="override a HabitatTaskConfig field, e.g. width=256 (repeatable)")
    parser.add_argument("--no-progress", action="store_true")


def _make_env(kwargs: dict) -> object:
    from finevln.envs import make_env

    return make_env(None, **kwargs)


def run(args: argparse.Namespace) -> int:
    from finevln.cli.eval import habitat_setup
    from finevln.core.config import ConfigError
    from finevln.envs.habitat import task_config
    from finevln.envs.habitat.collect import CollectSettings, collect

    if args.env != "habitat":
        print(f"finevln collect: --env {args.env!r} is not supported; the embedded benchmark's demonstrations come "
              "from `finevln generate`, Habitat's from `finevln collect --env habitat`", file=sys.stderr)
        return 2
    args.habitat_option = list(args.habitat_option) + [f"expert={args.expert}"]
    try:
        episodes_dir, env_kwargs = habitat_setup(args, "finevln collect")
        options = {k: v for k, v in env_kwargs.items() if k not in ("name", "scenes_dir", "task")}
        cfg = task_config(args.task, **options)  # type: ignore[arg-type]
        settings = CollectSettings(max_steps=cfg.max_steps, success_distance=cfg.success_distance,
                                   rgb_format=args.rgb_format, camera=cfg.camera_key)
        source = {"env": "habitat", "task": args.task, "episodes": str(episodes_dir), "expert": args.expert,
                  "resolution": [cfg.width, cfg.height], "hfov_deg": cfg.hfov_deg}
        summary = collect(episodes_dir, args.split, args.out, partial(_make_env, env_kwargs), settings,
                          limit=args.limit, progress=not args.no_progress, source=source)
    except (FileNotFoundError, ValueError, ConfigError, ImportError) as e:
        print(f"finevln collect: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    if not summary["merged"]:
        print(f"{summary['done']}/{summary['episodes']} episodes done; the split's files are written once every rank "
              "has finished (rerun to resume)", file=sys.stderr)
    return 0
