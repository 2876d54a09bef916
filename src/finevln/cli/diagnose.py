"""``finevln diagnose RUN``: why a trained policy fails. Prints Markdown, then one JSON line.

A discrete policy: teacher-forced confusion of greedy against expert actions on the run's
training and validation splits, the false-STOP hazard, the goal's visibility at the expert's
STOP, input reliance (accuracy, expert NLL and unchanged actions when the instruction, the
current view or the history comes from another frame), the closed-loop episodes of
``RUN/eval_val_unseen`` (or ``--eval-dir``) next to the stop-at-start floor; ``--pairs`` the
frames where shared-start training pairs part, ``--probe`` a linear grounding probe on the
head-query state. Always for a discrete policy: the expert action's teacher-forced NLL on train
and val frames against the action marginal's; ``--convergence`` the same and the closed-loop SR /
OS on ``--floor-split`` at every checkpoint the run kept (``train.keep_steps``; evaluations go to
RUN/convergence/, resumable). A continuous-trajectory policy: its stop head (p(stop) at and away
from the expert's STOP frames against the threshold, AUROC). A discrete policy's instruction swap
is written frame by frame to ``--out`` (default ``RUN/diagnose``) as ``instruction_swap.jsonl``,
which ``finevln eval RUN --rerun`` shows on the expert's frames; nothing else is written
(docs/diagnosis.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from finevln.cli.numbers import positive_int

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run directory or checkpoint directory")
    parser.add_argument("--samples", type=positive_int,
                        help="frames per split (default 1500 for a discrete policy, 3000 for the stop head)")
    parser.add_argument("--eval-dir", help="closed-loop results (default: RUN/eval_val_unseen)")
    parser.add_argument("--floor-split", default="val_unseen",
                        help="split of the closed-loop results (for the stop-at-start NE; default val_unseen)")
    parser.add_argument("--pairs", action="store_true",
                        help="also score the first frames of shared-start training episodes (shared_start=N data)")
    parser.add_argument("--probe", action="store_true", help="also fit the linear grounding probe on the query state")
    parser.add_argument("--convergence", action="store_true",
                        help="also the NLL and closed-loop SR / OS on --floor-split at every kept checkpoint")
    parser.add_argument("--eval-limit", type=positive_int,
                        help="--convergence: evaluate each checkpoint on the first N episodes (default: all)")
    parser.add_argument("--out", help="where the per-frame instruction swaps go (instruction_swap.jsonl; "
                        "default: RUN/diagnose)")


def run(args: argparse.Namespace) -> int:
    import torch

    from finevln.eval.convergence import evaluator_closed_loop
    from finevln.eval.diagnose import DiagnoseOptions, diagnose
    from finevln.train.checkpoint import resolve_checkpoint

    torch.set_num_threads(1)  # one core, as the diagnosis always ran (next to training jobs)
    closed_loop = None
    if args.convergence:
        import json

        root = json.loads((resolve_checkpoint(args.run) / "config.json").read_text())["data"]["root"]
        closed_loop = evaluator_closed_loop(root, args.floor_split, limit=args.eval_limit, progress=True)
    diagnose(args.run, DiagnoseOptions(samples=args.samples, pairs=args.pairs, probe=args.probe,
                                       convergence=args.convergence),
             eval_dir=args.eval_dir, floor_split=args.floor_split, emit=lambda line: print(line, flush=True),
             closed_loop=closed_loop, out_dir=args.out or Path(args.run) / "diagnose")
    return 0
