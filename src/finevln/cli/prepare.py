"""``finevln prepare --data DIR --out STORE --split train``: turn demonstrations into a prepared
store of future supervision (landmark parse, detections, future frames, teacher targets,
counterfactual negatives). Resumable: kill it and rerun the same command, it continues and
the result is identical. ``--shard i/N`` (or RANK / WORLD_SIZE under torchrun) prepares one
block of the episodes; the shard that finishes last writes the manifest.
``--processor qwen2_5_vl --model-dir DIR`` makes a store for the Qwen2.5-VL backbones (the model's
tokenizer and its own frozen vision encoder's f_enc; docs/qwen2_5_vl.md).
``finevln prepare --check STORE`` verifies a store (sizes, SHA-256, shapes, counts)."""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
import json
import os
import sys
from pathlib import Path

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", help="demonstrations directory (finevln generate output or InternData-N1 layout)")
    parser.add_argument("--out", help="store directory; each split goes to OUT/<split>/")
    parser.add_argument("--split", action="append", help="split to prepare (repeatable; default: train)")
    parser.add_argument("--config", help="YAML file with the PrepareConfig fields (top level or a 'prepare' section)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override of the config, e.g. targets.future_offset=8 (repeatable)")
    parser.add_argument("--parser", help="landmark parser: rules | llm | gt (default rules)")
    parser.add_argument("--parser-cache", help="parse cache file (default OUT/parse_cache.jsonl; not for gt)")
    parser.add_argument("--llm-url", help="OpenAI-compatible chat server for --parser llm")
    parser.add_argument("--llm-model", help="model name on that server")
    parser.add_argument("--detector", help="simulator | grounding_dino (default simulator)")
    parser.add_argument("--detector-model", help="local Grounding DINO folder")
    parser.add_argument("--geometry", help="geometry teacher: depth | vggt (default depth)")
    parser.add_argument("--vggt-checkpoint", help="local VGGT checkpoint for --geometry vggt")
    parser.add_argument("--world-model", help="counterfactual world model: simulator | learned | none (default simulator)")
    parser.add_argument("--world-model-path", help="folder of a learned world model (finevln train-world-model --out), "
                                                   "for --world-model learned")
    parser.add_argument("--vision-tower", help="pretrained vision tower folder (default DATA/vision_tower)")
    parser.add_argument("--processor", help="the backbone processor whose instruction ids and f_enc features the store "
                                            "holds: embedded | qwen2_5_vl | navila (default embedded)")
    parser.add_argument("--model-dir", help="local Qwen2.5-VL directory (Hugging Face layout) for --processor qwen2_5_vl "
                                            "(prepare.qwen.model_dir), or NaVILA checkpoint folder (VILA layout) for "
                                            "--processor navila (prepare.navila.model_dir)")
    parser.add_argument("--max-slots", type=positive_int, help="slots stored per step, >= 1 (default 18)")
    parser.add_argument("--shard", help="i/N: prepare the i-th of N blocks of episodes")
    parser.add_argument("--max-episodes", type=LIMIT, default=0, help="stop after N >= 0 episodes (rerun to continue; 0 = all, the default)")
    parser.add_argument("--retry-skipped", action="store_true", help="prepare the skipped episodes again")
    parser.add_argument("--wait", action="store_true",
                        help="if another unsharded prepare is writing this split, wait for it (default: refuse)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--check", metavar="STORE", help="verify the integrity of a prepared store and exit")


def parse_shard(text: str | None) -> tuple[int, int]:
    if text:
        try:
            i, n = (int(v) for v in text.split("/"))
        except ValueError:
            raise ValueError(f"--shard {text!r} must look like i/N, e.g. 0/4") from None
        return i, n
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    return (int(os.environ.get("RANK", "0") or 0), world) if world > 1 else (0, 1)


def build_config(args: argparse.Namespace):
    from finevln.core.config import apply_overrides, from_dict, load_yaml
    from finevln.prepare.pipeline import PrepareConfig

    data: dict = {}
    if args.config:
        data = load_yaml(args.config)
        data = data.get("prepare", data)
    flags = {
        "parser.name": args.parser, "parser.url": args.llm_url, "parser.model": args.llm_model,
        "detector.name": args.detector, "detector.model_path": args.detector_model, "geometry.name": args.geometry,
        "geometry.checkpoint": args.vggt_checkpoint, "world_model": args.world_model,
        "world_model_path": args.world_model_path,
        "vision_tower": args.vision_tower, "targets.max_slots": args.max_slots,
        "processor": args.processor,
        ("navila.model_dir" if args.processor == "navila" else "qwen.model_dir"): args.model_dir,
    }
    overrides = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None]
    data = apply_overrides(data, overrides + list(args.set))
    parser_name = data.get("parser", {}).get("name", "rules")
    if parser_name != "gt" and "cache" not in data.get("parser", {}):
        cache = args.parser_cache or str(Path(args.out) / "parse_cache.jsonl")
        data = apply_overrides(data, [f"parser.cache={json.dumps(cache)}"])
    return from_dict(PrepareConfig, data, "prepare")


def _check(store: str) -> int:
    from finevln.prepare.store import check_store

    results = check_store(store)
    bad = 0
    for split, problems in results.items():
        if problems:
            bad += len(problems)
            print(f"{split}: {len(problems)} problem(s)", file=sys.stderr)
            for p in problems:
                print(f"  {p}", file=sys.stderr)
        else:
            print(f"{split}: ok")
    print(json.dumps({"store": store, "splits": {s: len(p) for s, p in results.items()}, "ok": bad == 0}))
    return 1 if bad else 0


def run(args: argparse.Namespace) -> int:
    if args.check:
        return _check(args.check)
    if not args.data or not args.out:
        print("finevln prepare: --data and --out are required (or --check STORE)", file=sys.stderr)
        return 2
    from finevln.core.errors import one_line
    from finevln.prepare.pipeline import build_components, prepare_split

    config = build_config(args)
    shard = parse_shard(args.shard)
    from finevln.datasets.reader import open_dataset

    summary = {}
    env = None
    for split in args.split or ["train"]:
        try:
            source = open_dataset(args.data, split)
            if not source.episodes:
                raise ValueError(f"{args.data}: split {split!r} has no episodes")
            comps = build_components(config, args.data, env=env)
            report = prepare_split(source, args.out, split, config, comps, data_root=Path(args.data).resolve(),
                                   shard=shard, progress=not args.no_progress, max_episodes=args.max_episodes or None,
                                   retry_skipped=args.retry_skipped, wait=args.wait)
            env = getattr(comps.world_model, "env", None) or env  # one simulator per process, reused
        except KeyError as e:  # the others (ConfigError, StoreError, OSError, ValueError): main's one line
            print(f"finevln prepare: {one_line(e)}", file=sys.stderr)
            return 2
        summary[split] = {"dir": str(report.split_dir), "prepared": report.prepared, "done_before": report.done_before,
                          "rebuilt": sorted(report.rebuilt),
                          "skipped": report.skipped, "skipped_episodes": report.skipped_episodes, "frames": report.frames, "bytes": report.bytes_written,
                          "complete": report.manifest is not None}
        state = "complete, manifest written" if report.manifest else "this shard done; other episodes pending"
        rebuilt = f" ({len(report.rebuilt)} rebuilt: they differed from their record)" if report.rebuilt else ""
        print(f"{split}: {report.prepared} prepared{rebuilt}, {report.done_before} already done, "
              f"{sum(report.skipped.values())} skipped -> {report.split_dir} ({state})", file=sys.stderr)
        if report.manifest:
            sims = report.manifest["counts"]["negative_similarity"]
            print(f"{split}: cosine of the positive to its negatives (standardised f_enc, p10 / p50 / p90): "
                  + "; ".join(f"{k} " + (f"{s['p10']:.2f} / {s['p50']:.2f} / {s['p90']:.2f} (n {s['n']})" if s["n"] else "none")
                              for k, s in sims.items()), file=sys.stderr)
        if report.skipped_episodes:
            names = report.skipped_episodes
            print(f"{split}: skipped {', '.join(names[:20])}" + (f" and {len(names) - 20} more" if len(names) > 20 else "")
                  + f" (reasons in the *.skip.json files under {report.split_dir})", file=sys.stderr)
    print(json.dumps(summary))
    return 0
