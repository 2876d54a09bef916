"""``finevln train CONFIG [section.field=value ...]``: train a policy (baseline or FINE).

Runs in one process, or under ``torchrun --nproc_per_node N -m finevln train CONFIG``. Reruns
resume from the run's latest checkpoint (exactly: same losses as an uninterrupted run). With
``dagger.rounds`` > 0 it runs DAgger's rounds with the embedded simulator's expert (docs/dagger.md),
each resumable."""

from __future__ import annotations

import argparse
import json

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="experiment YAML (experiments/*.yaml)")
    parser.add_argument("overrides", nargs="*", help="dotted overrides, e.g. train.steps=200 fine.method=baseline")
    parser.add_argument("--no-resume", action="store_true", help="start from scratch even if checkpoints exist")
    parser.add_argument("--wait", action="store_true",
                        help="if another process is training this run, wait for it and then resume (default: refuse)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")


def run(args: argparse.Namespace) -> int:
    """Errors (a bad config, a missing data root, a resume with another config, a loss that is
    not finite, a full disk) are ``finevln.cli.main``'s: one line, exit 2."""
    from finevln.core.config import to_dict
    from finevln.train.config import load_experiment

    cfg = load_experiment(args.config, args.overrides)
    if args.print_config:
        print(json.dumps(to_dict(cfg), indent=2))
        return 0
    from finevln.runner.jobs import train_run

    result = train_run(cfg, resume=not args.no_resume, wait=args.wait)
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"run_dir": str(result.run_dir), "steps": result.steps,
                          "checkpoint": str(result.checkpoint) if result.checkpoint else None,
                          "last": result.last, "eval": result.eval}))
    return 0

