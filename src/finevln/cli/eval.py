"""``finevln eval CHECKPOINT --split val_unseen``: roll out a trained policy (its exported
inference module: no SGAD, no P_imp, no teachers, no world model) in the embedded houses and
score it with the VLN-CE metrics. Several worker processes; resumable (kill it and rerun, it
continues from ``OUT/episodes.rank*.jsonl``); under torchrun each rank takes its own scenes.
``--expert`` replays the recorded expert instead (validates the benchmark and the metrics).

Habitat VLN-CE: ``finevln eval RUN --env habitat --task r2r|rxr --scenes DIR --episodes DIR
--split val_unseen`` (RxR-CE splits are ``{split}_{role}``, e.g. ``val_unseen_guide``; keep
languages with ``--languages en-US,en-IN``); needs habitat-sim 0.3.x (docs/habitat.md)."""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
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
    parser.add_argument("--max-steps", type=positive_int,
                        help="step limit per episode, >= 1 (default: the data's dataset.json, 150 for the embedded "
                             "houses; --env habitat: the task's, 500 as VLN-CE; a data root without dataset.json "
                             "needs both --max-steps and --success-distance)")
    parser.add_argument("--success-distance", type=positive_float,
                        help="success threshold in metres, > 0 (default: the data's dataset.json; --env habitat: "
                             "the task's, 3.0 as VLN-CE)")
    parser.add_argument("--fastdtw", action="store_true", help="approximate DTW as VLN-CE's default (exact otherwise)")
    parser.add_argument("--expert", action="store_true", help="evaluate the recorded expert actions")
    parser.add_argument("--detector-at-inference", action="store_true",
                        help="feed FINE's location token l_t with simulator detections of the parsed landmarks at "
                             "test time even for a run whose config feeds the learned no-box token there "
                             "(fine.location_cue=none: the no-detector variant). "
                             "The default already follows the run's config, which by default (as the compiled "
                             "paper) detects at every observation; results go to RUN/eval_<split>_detector")
    parser.add_argument("--stop-threshold", type=float, default=None, metavar="P",
                        help="the embedded heads: STOP exactly where its probability exceeds P in (0, 1) (discrete: "
                             "the softmax's, else the most likely other action; continuous: instead of "
                             "backbone.continuous.stop_threshold); chosen on val_seen. Results go to "
                             "RUN/eval_<split>_stop<P>")
    parser.add_argument("--wait", action="store_true",
                        help="if another process is evaluating into the same output directory, wait for it (default: refuse)")
    parser.add_argument("--env", default=None,
                        help="environment of the ENVS table (miniworld, habitat); default: the run's env.name")
    parser.add_argument("--scenes", help="habitat: scene directory (habitat's data/scene_datasets, with mp3d/<scan>/)")
    parser.add_argument("--episodes", help="habitat: VLN-CE episode directory (e.g. R2R_VLNCE_v1-3_preprocessed)")
    parser.add_argument("--task", choices=["r2r", "rxr"], default="r2r", help="habitat: R2R-CE or RxR-CE settings")
    parser.add_argument("--languages", help="keep only these instruction languages, comma-separated (RxR-CE)")
    parser.add_argument("--habitat-option", action="append", default=[], metavar="KEY=VALUE",
                        help="habitat: override a HabitatTaskConfig field, e.g. gpu_device_id=1 (repeatable)")
    parser.add_argument("--model-dir", help="Qwen2.5-VL and NaVILA policies: the model directory it was trained with, where it "
                        "is on this machine (default: the one its config records; an export does not copy it)")
    parser.add_argument("--rerun", metavar="OUT.rrd",
                        help="also record the first --record episodes for rerun's viewer: the policy's and the "
                             "expert's paths on the map, per-step action probabilities (discrete) or waypoints and "
                             "p(stop) (continuous), FINE's slot attention, the instruction swap where finevln "
                             "diagnose computed it (needs the viz extra: pip install 'finevln[viz]')")
    parser.add_argument("--record", type=positive_int, metavar="N",
                        help="with --rerun: how many episodes to record, the first of the evaluation's (default 1)")
    parser.add_argument("--diagnose", metavar="DIR",
                        help="with --rerun: finevln diagnose's output (its instruction_swap.jsonl; default: "
                             "RUN/diagnose when it is there)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--no-progress", action="store_true")


def checkpoint_data_root(checkpoint: str) -> tuple[Path, str]:
    """(checkpoint directory, data root it was trained on). An exported folder is checked
    against its manifest before its config is read."""
    from finevln.core.io import read_json
    from finevln.eval.exported import is_export, verify_export
    from finevln.train.checkpoint import resolve_checkpoint
    from finevln.train.config import check_schema

    ckpt = resolve_checkpoint(checkpoint)
    if is_export(ckpt):
        verify_export(ckpt)
    cfg = check_schema(read_json(ckpt / "config.json"), ckpt)
    try:
        return ckpt, cfg["data"]["root"]
    except (KeyError, TypeError):
        raise ValueError(f"{ckpt / 'config.json'}: no data.root; is this a finevln run?") from None


def known_splits(data_root: str | Path) -> list[str]:
    from finevln.datasets.vlnce import known_splits as splits

    return splits(data_root)


def parse_options(items: list[str]) -> dict[str, object]:
    """``key=value`` strings with YAML-typed values (``gpu_device_id=1``, ``semantic=false``)."""
    import yaml

    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--habitat-option {item!r}: expected KEY=VALUE")
        out[key.strip()] = yaml.safe_load(value)
    return out


def habitat_setup(args: argparse.Namespace, command: str) -> tuple[Path, dict[str, object]]:
    """(episode directory, env kwargs) for ``--env habitat``, after the checks that need no
    simulator: habitat-sim importable, directories, split, dataset version, scenes present."""
    from finevln.datasets.reader import open_dataset
    from finevln.envs.habitat import require_habitat_sim, task_config
    from finevln.envs.habitat.episodes import check_dataset_version, check_scenes

    if not args.scenes or not args.episodes:
        raise ValueError(f"{command} --env habitat needs --scenes DIR and --episodes DIR")
    options = parse_options(args.habitat_option)
    cfg = task_config(args.task, **options)  # type: ignore[arg-type]
    episodes_dir = Path(args.episodes)
    if not episodes_dir.is_dir():
        raise FileNotFoundError(f"episode directory {episodes_dir} does not exist")
    check_dataset_version(episodes_dir, cfg.dataset_version, args.split)
    check_scenes(open_dataset(episodes_dir, args.split).episodes, args.scenes)
    require_habitat_sim()
    return episodes_dir, {"name": "habitat", "scenes_dir": str(args.scenes), "task": args.task, **options}


def run_env(checkpoint: str | None) -> str:
    """The ``env.name`` of the run's resolved config (``miniworld`` for an older run, for the
    expert, or when the run cannot be read here: the evaluator names that problem itself)."""
    import json

    from finevln.train.checkpoint import resolve_checkpoint

    if not checkpoint:
        return "miniworld"
    try:
        saved = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text())
    except (OSError, ValueError):
        return "miniworld"
    return str(saved.get("env", {}).get("name", "miniworld"))


def run(args: argparse.Namespace) -> int:
    from finevln.core.config import ConfigError
    from finevln.envs import ENVS
    from finevln.eval.evaluator import AgentSpec, EvalSettings, evaluate

    if (args.record or args.diagnose) and not args.rerun:
        print("finevln eval: --record and --diagnose go with --rerun OUT.rrd (the recording they fill)", file=sys.stderr)
        return 2
    if args.rerun:
        from finevln.viz.rerun import require_rerun

        require_rerun()  # before the evaluation: one line saying how to install it
    if args.env is None:
        args.env = run_env(args.checkpoint)
    if args.env not in ENVS:
        print(f"finevln eval: unknown environment {args.env!r}; known environments: {', '.join(sorted(ENVS))}",
              file=sys.stderr)
        return 2
    env_kwargs: dict[str, object] = {}
    if args.env == "habitat":
        if args.expert:
            print("finevln eval: --expert replays recorded demonstrations; for Habitat collect them with "
                  "`finevln collect --env habitat` and evaluate a policy trained on them", file=sys.stderr)
            return 2
        try:
            args.data, env_kwargs = habitat_setup(args, "finevln eval")
        except (FileNotFoundError, ValueError, ConfigError, ImportError) as e:
            print(f"finevln eval: {e}", file=sys.stderr)
            return 2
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
        ckpt, trained_root = checkpoint_data_root(args.checkpoint)
        data_root = Path(args.data or trained_root)
        if args.stop_threshold is not None and not 0.0 < args.stop_threshold < 1.0:
            print(f"finevln eval: --stop-threshold {args.stop_threshold}: a probability in (0, 1)", file=sys.stderr)
            return 2
        spec = AgentSpec("checkpoint", str(ckpt), args.device, detector_at_inference=args.detector_at_inference,
                         stop_threshold=args.stop_threshold, model_dir=args.model_dir or "")
        suffix = ("_detector" if args.detector_at_inference else "") + (
            f"_stop{args.stop_threshold:g}" if args.stop_threshold is not None else "")
        from finevln.eval.exported import is_export

        prefix = f"eval_habitat_{args.task}_" if args.env == "habitat" else "eval_"
        # an exported folder stays as its manifest lists it: its evaluation goes next to it
        default_out = (ckpt.parent / f"{ckpt.name}_{prefix}{args.split}{suffix}" if is_export(ckpt)
                       else ckpt.parent.parent / f"{prefix}{args.split}{suffix}")
        out = Path(args.out or default_out)
    splits = known_splits(data_root)
    if args.split not in splits:
        print(f"finevln eval: split {args.split!r} does not exist in {data_root}; known splits: "
              f"{', '.join(splits) or 'none (is this a finevln data directory?)'}", file=sys.stderr)
        return 2
    settings = EvalSettings(max_steps=args.max_steps, success_distance=args.success_distance, exact_dtw=not args.fastdtw)
    languages = tuple(x.strip() for x in args.languages.split(",") if x.strip()) if args.languages else None
    summary = evaluate(data_root, args.split, out, spec, workers=args.workers, settings=settings,
                       env_kwargs=env_kwargs, limit=args.limit or None, languages=languages,
                       progress=not args.no_progress, wait=args.wait)
    print(metrics_table([("agent", summary)]))
    print(f"\nsuccess distance {summary['success_distance']} m, step limit {summary['max_steps']} "
          f"(from {summary['settings_from']})")
    print(f"per-episode results and trajectories: {out}/episodes.rank*.jsonl; aggregate: {out}/metrics.json")
    if args.rerun:
        from finevln.viz.rollout import record_evaluation, swaps_file

        run_dir = spec.path and Path(spec.path).parent.parent
        swaps = swaps_file(args.diagnose) if args.diagnose else swaps_file(
            args.checkpoint and Path(args.checkpoint) / "diagnose", run_dir and Path(run_dir) / "diagnose")
        if args.diagnose and swaps is None:
            print(f"finevln eval: --diagnose {args.diagnose}: no instruction_swap.jsonl there (finevln diagnose RUN "
                  "--out DIR writes it)", file=sys.stderr)
            return 2
        path = record_evaluation(spec, data_root, args.split, args.rerun, count=args.record or 1, summary=summary,
                                 eval_dir=out, env_kwargs=env_kwargs, limit=args.limit or None, languages=languages,
                                 swaps=swaps, progress=not args.no_progress)
        print(f"recording of {min(args.record or 1, summary['episodes_expected'])} episodes for rerun's viewer: {path}"
              f"{f' (instruction swaps from {swaps})' if swaps else ''}")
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
