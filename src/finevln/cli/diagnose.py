"""``finevln diagnose RUN``: why a trained policy fails. Prints Markdown, then one JSON line.

A discrete policy: teacher-forced confusion of greedy against expert actions on the run's
training and validation splits, the false-STOP hazard, the goal's visibility at the expert's
STOP, input reliance (accuracy, expert NLL and unchanged actions when the instruction, the
current view or the history comes from another frame), the closed-loop episodes of
``RUN/eval_val_unseen`` (or ``--eval-dir``) next to the stop-at-start floor; ``--pairs`` the
frames where shared-start training pairs part, ``--probe`` a linear grounding probe on the
head-query state. A continuous-trajectory policy: its stop head (p(stop) at and away from the
expert's STOP frames against the threshold, AUROC). Nothing is written."""

from __future__ import annotations

import argparse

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


def run(args: argparse.Namespace) -> int:
    import torch

    from finevln.eval.diagnose import DiagnoseOptions, diagnose

    torch.set_num_threads(1)  # one core, as the diagnosis always ran (next to training jobs)
    diagnose(args.run, DiagnoseOptions(samples=args.samples, pairs=args.pairs, probe=args.probe),
             eval_dir=args.eval_dir, floor_split=args.floor_split, emit=lambda line: print(line, flush=True))
    return 0
