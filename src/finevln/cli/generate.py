"""``finevln generate --out DIR [--config YAML] [--preset embedded|tiny|one_room] [key=value ...]``"""

from __future__ import annotations

import argparse
import json

HELP = (
    "Generate the embedded MiniWorld benchmark: houses, episodes (VLN-CE files) and expert "
    "demonstrations (LeRobot v2.1 trajectories). Resumable: rerun the same command after an "
    "interruption. Overrides are dotted config fields, e.g. train_houses=4 house.max_rooms=3 workers=2."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="data root to write (or resume)")
    parser.add_argument("--config", help="YAML with GenerateConfig fields")
    from finevln.envs.miniworld.generate import DEFAULT_PRESET, PRESET_HELP, PRESETS

    parser.add_argument("--preset", choices=list(PRESETS), default=DEFAULT_PRESET,
                        help=f"starting values before --config and overrides ({PRESET_HELP})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("overrides", nargs="*", help="dotted overrides, e.g. train_houses=4 width=128")


def build_config(args: argparse.Namespace):
    from finevln.core.config import apply_overrides, deep_merge, from_dict, load_yaml, to_dict
    from finevln.envs.miniworld.generate import PRESETS, GenerateConfig

    data = to_dict(PRESETS[args.preset]())
    if args.config:
        data = deep_merge(data, load_yaml(args.config))
    data = apply_overrides(data, list(args.overrides))
    return from_dict(GenerateConfig, data, "generate")


def run(args: argparse.Namespace) -> int:
    from finevln.envs.miniworld.generate import generate_dataset

    cfg = build_config(args)  # a ConfigError is one line on stderr, exit 2 (finevln.cli.main)
    summary = generate_dataset(args.out, cfg, progress=not args.no_progress)
    for split, s in summary["splits"].items():
        failed = sum(s["failed"].values())
        print(f"{split}: {s['episodes']} episodes in {s['scenes']} houses, {s['frames']} frames, "
              f"{100 * s['share_not_visible_at_start']:.0f}% of instruction landmarks not visible at t=0"
              + (f", {failed} episodes given up" if failed else ""))
    print(json.dumps({"out": str(args.out), "success_distance": summary["success_distance"]}))
    return 0
