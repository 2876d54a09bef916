"""``finevln demo``: the whole chain on the embedded benchmark, offline, on a CPU.

1. generate the procedural MiniWorld houses, episodes and expert demonstrations (or reuse them);
2. pretrain the frozen vision tower on random views of the training houses (or reuse it);
3. draw the nested budgets and prepare the store of future supervision (landmark parse,
   simulator detections, future frames, teacher targets, simulator counterfactuals);
4. start the backbone from its grounding-pretrained VLM (shipped with the package for the
   embedded default, else pretrained here) and build the co-training question bank;
5. train the plain baseline and FINE on the same budget, same seed, same number of steps;
6. evaluate both on val_unseen with the VLN-CE metrics;
7. print a Markdown table and write plots: training curves of every loss term, SR/SPL by
   method, top-down trajectories of both agents on a few episodes, and each stage's time.

The default is the protocol's D30 row (table 1 of ``results/PROTOCOL.md``, seed 0: 30% of the
demonstrations, where the paper expects FINE's gain to be largest), which fits in about 20
minutes on 2 cores; ``--budget D100`` runs the full-budget row (about 25 minutes more).

Every step is cached: a rerun (or a rerun after an interruption) continues where it stopped.
"""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
import time
from pathlib import Path

HELP = __doc__

# ``--preset tiny``: a policy small enough that the whole chain is a one-minute smoke run.
TINY_OVERRIDES = (
    "backbone.vlm.hidden_size=32", "backbone.vlm.num_layers=1", "backbone.vlm.num_heads=2",
    "backbone.vlm.history_frames=2", "backbone.vlm.history_tokens=1", "fine.num_slots=3", "fine.sgad_width=16",
    "fine.contrastive_dim=8", "fine.oae_heads=2", "fine.qpool_heads=2", "fine.sgad_heads=2", "train.steps=6",
    "train.batch_size=8", "train.log_every=2", "train.ckpt_every=6", "train.eval_batches=1",
    # the grounding pretraining at smoke size (used when the experiment config turns it on)
    "grounding.train_pairs=40", "grounding.val_pairs=16", "grounding.steps=8", "grounding.batch_size=16",
    "grounding.warmup_steps=2", "grounding.cotrain_batch=8",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", help="data root (default data/embedded, data/tiny with --preset tiny; reused if present)")
    parser.add_argument("--out", help="where runs, evaluations, table and plots go (default outputs/demo, "
                                      "outputs/demo-tiny with --preset tiny)")
    parser.add_argument("--policy", default="discrete", choices=("discrete", "continuous"),
                        help="policy class: discrete (NaVILA-like) or continuous (InternVLA-N1-like)")
    parser.add_argument("--budget", default="D30", choices=("D30", "D70", "D100"),
                        help="demonstration budget (default D30, the protocol's scarce-data row; D100 trains 3x longer)")
    parser.add_argument("--seed", type=count, default=0, help="training seed, >= 0 (default 0)")
    parser.add_argument("--workers", type=positive_int, default=2,
                        help="processes for generation, evaluation, and training (baseline and FINE train side by "
                             "side, one thread each, when >= 2)")
    from finevln.envs.miniworld.generate import DEFAULT_PRESET, PRESET_HELP, PRESETS

    parser.add_argument("--preset", default=DEFAULT_PRESET, choices=list(PRESETS),
                        help=f"{PRESET_HELP}; tiny also trains a tiny policy (default {DEFAULT_PRESET}; data in "
                             "data/<preset>, outputs in outputs/demo-<preset> unless given)")
    parser.add_argument("--eval-limit", type=LIMIT, default=0, help="evaluate only the first N >= 0 val_unseen episodes (0 = all, the default)")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides for both training runs")


def run(args: argparse.Namespace) -> int:
    from finevln.cli.eval import metrics_table
    from finevln.eval import plots
    from finevln.runner.reproduce import EXPERIMENTS_DIR
    from finevln.eval.evaluator import load_results
    from finevln.build import ensure_pipeline
    from finevln.train.config import load_experiment
    from finevln.core.io import atomic_write_json, atomic_write_text

    started = time.time()
    preset = getattr(args, "preset", "embedded")
    tiny = preset == "tiny"
    args.data = args.data or f"data/{preset}"
    args.out = args.out or ("outputs/demo" if preset == "embedded" else f"outputs/demo-{preset}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    say = lambda m: print(f"[demo {time.time() - started:6.0f}s] {m}", flush=True)  # noqa: E731

    stages: dict[str, float] = {}
    data_root = Path(args.data)
    store = data_root / "prepared"
    base = EXPERIMENTS_DIR / f"base_{args.policy}.yaml"
    methods = {"baseline": ["fine.method=baseline"], "FINE": ["fine.method=fine"]}
    preset_overrides = list(TINY_OVERRIDES) if tiny else []
    runs: dict[str, Path] = {}
    configs = {}
    from dataclasses import replace

    from finevln.core.config import run_key

    for name, extra in methods.items():
        cfg = load_experiment(base, [f"data.root={data_root}", f"data.store={store}",
                                     f"data.budget={args.budget}", f"train.seed={args.seed}", f"name=demo-{name}",
                                     *extra, *preset_overrides, *args.overrides])
        # keyed by the resolved config: a rerun with the same settings resumes, other settings train anew
        run_dir = out / "runs" / f"{name}-{run_key(cfg)[:8]}"
        configs[name] = replace(cfg, output_dir=str(run_dir))
        runs[name] = run_dir

    def grounding() -> dict[str, float]:
        """The backbone's grounding-pretrained VLM and the co-training question bank: they need
        the tower, not the store, so they are built while the store is prepared."""
        t = time.time()
        if any(c.grounding.used for c in configs.values()):
            from finevln.qa_pretraining.pretrain import ensure_cotrain_banks, ensure_pretrained_for

            say("4/7 the backbone's grounding pretraining and question bank (training houses only; cached, the "
                "same for both methods), while the store is prepared")
            for path in ensure_pretrained_for(list(configs.values()), log=say, threads=max(1, args.workers)):
                say(f"    pretrained VLM in {path}")
            # built here once, so the two training processes do not wait on each other for it
            for n in ensure_cotrain_banks(list(configs.values()), log=say, threads=max(1, args.workers)):
                say(f"    co-training question bank: {n} questions")
        return {"grounding": time.time() - t}

    say(f"1-4/7 data, vision tower, budgets, prepared store in {args.data}")
    pipe = ensure_pipeline(data_root, workers=args.workers, log=say, preset=preset, while_preparing=grounding)
    stages.update(pipe.seconds)

    t = time.time()
    say(f"5-6/7 training {' and '.join(methods)} ({args.policy} policy, budget {args.budget}) -> {out / 'runs'}, "
        "then evaluating each on val_unseen" + (" side by side (one core each)" if args.workers >= 2 else ""))
    done = _train_and_evaluate_all(configs, str(pipe.data_root), args.eval_limit or None, parallel=args.workers >= 2,
                                   eval_workers=args.workers, log=say)
    results: dict[str, dict] = {}
    for name, d in done.items():
        results[name] = d["results"]
        say(f"    {name}: {d['steps']} steps in {d['train_seconds'] / 60:.1f} min, last losses " +
            ", ".join(f"{k} {v:.3f}" for k, v in d["last"].items() if k.startswith("L_")) +
            f"; evaluated in {d['eval_seconds'] / 60:.1f} min")
    # the two jobs overlap (one evaluates while the other still trains): each stage's time is the
    # longer job's
    stages["training"] = max(d["train_seconds"] for d in done.values())
    stages["evaluation"] = time.time() - t - stages["training"]

    say("7/7 table and plots")
    t = time.time()
    table = metrics_table(list(results.items()))
    curves = plots.training_curves(runs, out / "training_curves.png")
    bars = plots.metric_bars(results, out / "sr_spl.png")
    records = {name: load_results(run_dir / "eval_val_unseen") for name, run_dir in runs.items()}
    shown = _interesting_episodes(records, 4)
    trajs = plots.trajectories(pipe.data_root, "val_unseen", shown, records, out / "trajectories.png")
    stages["report"] = time.time() - t
    stages["total"] = time.time() - started
    times = stage_table(stages)
    atomic_write_json(out / "results.json", {"policy": args.policy, "budget": args.budget, "seed": args.seed,
                                             "results": results, "stage_seconds": stages,
                                             "total_seconds": stages["total"]})
    atomic_write_text(out / "results.md", f"# finevln demo ({args.policy} policy, budget {args.budget}, seed {args.seed})\n\n"
                      f"{table}\n\n![training curves](training_curves.png)\n\n![SR/SPL](sr_spl.png)\n\n"
                      f"![trajectories](trajectories.png)\n\n## Stage times (this run; a cached stage takes ~0 s)\n\n"
                      f"{times}\n")
    print()
    print(table)
    print()
    print(times)
    print()
    print(f"finished in {stages['total'] / 60:.1f} min. Outputs in {out}/:")
    for p in (out / "results.md", curves, bars, trajs, *(r / "metrics.csv" for r in runs.values())):
        print(f"  {p}")
    print(f"  TensorBoard: tensorboard --logdir {out / 'runs'}")
    return 0


STAGES = {"generate": "generate houses, episodes, expert demonstrations", "vision_tower": "frozen vision tower",
          "prepare": "prepared store (train, val_seen), with the next line inside it",
          "grounding": "grounding-pretrained VLM + question bank (while the store is prepared)",
          "training": "baseline and FINE training", "evaluation": "both evaluated on val_unseen",
          "report": "table and plots", "total": "total"}


def stage_table(seconds: dict[str, float]) -> str:
    """A Markdown table of the stage times (minutes) of one demo run."""
    lines = ["| stage | minutes |", "|---|---|"]
    for key, label in STAGES.items():
        if key in seconds:
            lines.append(f"| {label} | {seconds[key] / 60:.1f} |")
    return "\n".join(lines)


def _train_and_evaluate_all(configs: dict, data_root: str, limit: int | None, parallel: bool,
                            eval_workers: int, log) -> dict[str, dict]:
    """Train and evaluate every config with the experiment runner (``finevln.runner.jobs``):
    with ``parallel`` in one spawned process each (one thread and one evaluation worker each, so
    the two use two cores without OpenMP oversubscription, and the one that finishes training
    first evaluates while the other still trains), under one progress bar that follows the runs'
    metrics.csv and episode files. A rerun resumes each job where it stopped."""
    from finevln.core.locks import LockedError
    from finevln.runner.jobs import RunJob, run_jobs

    jobs = [RunJob(name, cfg, data_root, eval_split="val_unseen", eval_workers=1 if parallel else eval_workers,
                   eval_limit=limit) for name, cfg in configs.items()]
    outs = run_jobs(jobs, processes=len(jobs) if parallel else 1, progress=True, log=log,
                    desc="train + evaluate " + " + ".join(configs))
    for job, out in zip(jobs, outs):
        if out is None:
            raise LockedError(f"{job.run_dir}: another process is training or evaluating this run; rerun when it has "
                              "finished")
    return dict(zip(configs, outs))


def _interesting_episodes(records: dict[str, list[dict]], n: int) -> list[str]:
    """Episodes where the agents disagree first (one succeeds, the other not), then the rest."""
    per = [{r["episode_id"]: r for r in rows} for rows in records.values()]
    common = sorted(set.intersection(*(set(p) for p in per))) if per else []
    disagree = [e for e in common if len({p[e]["SR"] for p in per}) > 1]
    rest = [e for e in common if e not in disagree]
    return (disagree + rest)[:n]
