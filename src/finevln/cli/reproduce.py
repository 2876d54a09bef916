"""``finevln reproduce EXPERIMENT``: train and evaluate every row x seed of one of the
paper's tables or a committed pilot (``experiments/<EXPERIMENT>/``, one YAML per row), writing
``results/<EXPERIMENT>/summary.json`` and ``report.md`` as runs finish. Interrupt and rerun
the same command to resume: finished runs are skipped, a half-trained run resumes from its
last checkpoint, a half-evaluated one from its progress file.

Extra ``section.field=value`` arguments override every row (e.g. ``train.epochs=1
data.root=data/embedded``). The data (generation, vision tower, budgets, prepared store) must
exist: ``finevln demo`` or ``finevln reproduce --prepare`` makes it.

``--jobs N`` runs N worker processes (one thread each; the experiment runner,
``finevln.runner.jobs``); several invocations in different terminals share the rows through
run locks. An experiment with a ``diagnose:`` section also diagnoses every run
(``finevln diagnose``, written next to its evaluation)."""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
import sys

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("experiment", nargs="?", help="experiment name (a folder of experiments/); omit to list them")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides applied to every row")
    parser.add_argument("--seeds", help="comma-separated seeds (default: the experiment's)")
    parser.add_argument("--rows", help="comma-separated row names (default: all)")
    parser.add_argument("--results", help="results directory (default results/<EXPERIMENT>)")
    parser.add_argument("--runs", default="runs/reproduce", help="where the runs go (default runs/reproduce)")
    parser.add_argument("--eval-limit", type=LIMIT, help="evaluate only the first N >= 0 episodes of the split (0 = all; default: the experiment's eval_limit)")
    parser.add_argument("--prepare", action="store_true",
                        help="first make the data the rows read (generate, vision tower, budgets, store) if missing")
    parser.add_argument("--data", default="data/embedded", help="data root for --prepare (default data/embedded)")
    from finevln.envs.miniworld.generate import DEFAULT_PRESET, PRESETS

    parser.add_argument("--preset", default=DEFAULT_PRESET, choices=list(PRESETS),
                        help="benchmark variant --prepare generates (default embedded; one_room: the single-room "
                             "variant of experiments/budget_table_one_room)")
    parser.add_argument("--experiments", help="folder of experiment folders (default: the repository's experiments/)")
    parser.add_argument("--jobs", type=positive_int, default=1,
                        help="worker processes side by side, one torch thread each (default 1; use the number of cores)")


def run(args: argparse.Namespace) -> int:
    from finevln.core.config import ConfigError
    from finevln.runner.reproduce import known_experiments, run_experiment

    if not args.experiment:
        print("known experiments: " + ", ".join(known_experiments(args.experiments)))
        return 0
    if args.prepare:
        from finevln.build import ensure_pipeline

        ensure_pipeline(args.data, preset=args.preset)
    if args.jobs < 1:
        print(f"finevln reproduce: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return 2
    kwargs = dict(
        overrides=list(args.overrides),
        seeds=[int(s) for s in args.seeds.split(",")] if args.seeds else None,
        rows=args.rows.split(",") if args.rows else None,
        results_dir=args.results,
        runs_dir=args.runs,
        eval_limit=args.eval_limit,
        experiments_root=args.experiments,
    )
    try:
        from finevln.runner.reproduce import ensure_pretraining

        ensure_pretraining(args.experiment, **kwargs, threads=args.jobs)  # once, before the jobs start
        run_experiment(args.experiment, **kwargs, jobs=args.jobs)
    except (ConfigError, FileNotFoundError) as e:
        print(f"finevln reproduce: {e}", file=sys.stderr)
        return 2
    print(f"\nreport: {args.results or 'results/' + args.experiment}/report.md")
    return 0
