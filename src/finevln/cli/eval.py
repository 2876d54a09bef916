"""``finevln eval CHECKPOINT --split val_unseen``: roll out a trained policy (its exported
inference module: no SGAD, no P_imp, no teachers, no world model) in the embedded houses and
score it with the VLN-CE metrics. Several worker processes; resumable (kill it and rerun, it
continues from ``OUT/episodes.rank*.jsonl``); under torchrun each rank takes its own scenes.
``--expert`` replays the recorded expert instead (validates the benchmark and the metrics)."""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
import json
import sys
from pathlib import Path

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", nargs="?", help="run directory, checkpoint directory or exported folder "
                        "(finevln export; refused if it does not match its manifest); omit with --expert")
    parser.add_argument("--split", default="val_unseen", help="split to evaluate (default val_unseen)")
    parser.add_argument("--data", help="data directory (default: the one the checkpoint was trained on)")
    parser.add_argument("--out", help="output directory (default: RUN/eval_<split>)")
    parser.add_argument("--workers", type=positive_int, default=2, help="worker processes, one env each, >= 1 (default 2)")
    parser.add_argument("--limit", type=LIMIT, default=0, help="evaluate only the first N >= 0 episodes (sorted by scene, id; 0 = all, the default)")
    parser.add_argument("--max-steps", type=positive_int, help="step limit per episode, >= 1 (default: 500 as VLN-CE, 150 for the embedded houses)")
    parser.add_argument("--success-distance", type=positive_float, help="success threshold in metres, > 0 (default: the data's)")
    parser.add_argument("--fastdtw", action="store_true", help="approximate DTW as VLN-CE's default (exact otherwise)")
    parser.add_argument("--expert", action="store_true", help="evaluate the recorded expert actions")
    parser.add_argument("--detector-at-inference", action="store_true",
                        help="feed FINE's location token with simulator detections of the parsed landmarks at test "
                             "time (the paper discards the detector: a diagnostic of the train/test gap of l_t); "
                             "results go to RUN/eval_<split>_detector by default")
    parser.add_argument("--wait", action="store_true",
                        help="if another process is evaluating into the same output directory, wait for it (default: refuse)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-progress", action="store_true")


def checkpoint_data_root(checkpoint: str) -> tuple[Path, str]:
    """(checkpoint directory, data root it was trained on)."""
    from finevln.train.checkpoint import resolve_checkpoint

    ckpt = resolve_checkpoint(checkpoint)
    cfg = json.loads((ckpt / "config.json").read_text())
    return ckpt, cfg["data"]["root"]


def known_splits(data_root: str | Path) -> list[str]:
    return sorted(p.name[: -len(".json.gz")] for p in (Path(data_root) / "episodes").glob("*.json.gz")
                  if not p.name.endswith("_gt.json.gz"))


def run(args: argparse.Namespace) -> int:
    from finevln.eval.evaluator import AgentSpec, EvalSettings, evaluate

    if args.expert:
        if not args.data:
            print("finevln eval: --expert needs --data DIR", file=sys.stderr)
            return 2
        spec, data_root = AgentSpec("expert"), Path(args.data)
        out = Path(args.out or Path(args.data) / f"eval_expert_{args.split}")
    else:
        if not args.checkpoint:
            print("finevln eval: give a CHECKPOINT (run directory) or --expert", file=sys.stderr)
            return 2
        try:
            ckpt, trained_root = checkpoint_data_root(args.checkpoint)
        except (FileNotFoundError, ValueError, KeyError) as e:
            print(f"finevln eval: {e}", file=sys.stderr)
            return 2
        data_root = Path(args.data or trained_root)
        spec = AgentSpec("checkpoint", str(ckpt), args.device, detector_at_inference=args.detector_at_inference)
        suffix = "_detector" if args.detector_at_inference else ""
        from finevln.eval.exported import is_export

        # an exported folder stays as its manifest lists it: its evaluation goes next to it
        default_out = (ckpt.parent / f"{ckpt.name}_eval_{args.split}{suffix}" if is_export(ckpt)
                       else ckpt.parent.parent / f"eval_{args.split}{suffix}")
        out = Path(args.out or default_out)
    splits = known_splits(data_root)
    if args.split not in splits:
        print(f"finevln eval: split {args.split!r} does not exist in {data_root}; known splits: "
              f"{', '.join(splits) or 'none (is this a finevln data directory?)'}", file=sys.stderr)
        return 2
    try:
        settings = EvalSettings(max_steps=args.max_steps, success_distance=args.success_distance,
                                exact_dtw=not args.fastdtw)
        summary = evaluate(data_root, args.split, out, spec, workers=args.workers, settings=settings,
                           limit=args.limit or None, progress=not args.no_progress, wait=args.wait)
    except (FileNotFoundError, ValueError) as e:
        print(f"finevln eval: {e}", file=sys.stderr)
        return 2
    print(metrics_table([("agent", summary)]))
    print(f"\nper-episode results and trajectories: {out}/episodes.rank*.jsonl; aggregate: {out}/metrics.json")
    missing = summary.get("episodes_missing") or []
    if missing or summary["episodes"] != summary["episodes_expected"]:
        # never a table over fewer episodes than asked for with exit status 0
        shown = ", ".join(missing[:10]) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
        print(f"finevln eval: incomplete: {summary['episodes']} of {summary['episodes_expected']} episodes have a "
              f"result; missing: {shown} (errors in {out}/failed.rank*.jsonl; rerun the same command to retry)",
              file=sys.stderr)
        return 1
    return 0


def metrics_table(rows: list[tuple[str, dict]]) -> str:
    head = "| method | episodes | NE (m) | OS | SR | SPL | nDTW | sDTW |\n|---|---|---|---|---|---|---|---|"
    lines = [head]
    for name, m in rows:
        lines.append(f"| {name} | {m['episodes']} | {m['NE']:.2f} | {100 * m['OS']:.1f} | {100 * m['SR']:.1f} | "
                     f"{100 * m['SPL']:.1f} | {100 * m['nDTW']:.1f} | {100 * m['sDTW']:.1f} |")
    return "\n".join(lines)
