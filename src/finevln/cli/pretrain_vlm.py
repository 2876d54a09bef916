"""``finevln pretrain-vlm CONFIG [section.field=value ...]``: pretrain the embedded backbone's
small VLM on grounding questions about the training houses (answered from simulator ground
truth; no demonstrations), once per config. ``finevln train`` with ``grounding.pretrain=true``
starts from it (and builds it first when it is missing); ``demo`` and ``reproduce`` build it
before they start training jobs. Prints the held-out accuracy per question type (views of
the val_unseen houses) next to the majority answer's share.

    finevln pretrain-vlm experiments/base_discrete.yaml
    finevln pretrain-vlm experiments/base_discrete.yaml grounding.steps=500 data.root=data/tiny
"""

from __future__ import annotations

import argparse
import json
import sys

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="experiment YAML (its data.root, backbone and grounding sections are used)")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides")
    parser.add_argument("--force", action="store_true", help="pretrain again even if a matching checkpoint is cached")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def accuracy_table(table: dict) -> str:
    lines = ["| question | held-out accuracy | majority answer | n |", "|---|---|---|---|"]
    for q, row in table.items():
        lines.append(f"| {q} | {row['accuracy']:.3f} | {row['majority']:.3f} | {row['n']} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from finevln.core.io import read_json
    from finevln.qa_pretraining.pretrain import META, ensure_pretrained_vlm
    from finevln.train.config import load_experiment

    cfg = load_experiment(args.config, args.overrides)
    out = ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding,
                                log=lambda m: print(m, file=sys.stderr), progress=not args.no_progress,
                                force=args.force)
    meta = read_json(out / META)
    table = meta.get("held_out_accuracy") or {}
    if table:
        print(accuracy_table(table))
    print(json.dumps({"out": str(out), "held_out_accuracy": table, "seconds": meta.get("seconds")}, indent=2))
    return 0
