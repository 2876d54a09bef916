"""``finevln train-world-model --data DIR --budget D70 [--out DIR]``: train the learned world
model (an action-conditioned next-frame video model) on the training demonstrations of one
budget only, so that the counterfactual negatives of that budget's store leak no other data.
Resumable: kill it and rerun the same command, it continues from its last checkpoint
(safetensors) and ends with the same weights. Then ``finevln prepare --world-model learned
--world-model-path DIR``."""

from __future__ import annotations

import argparse
import json
import sys

from finevln.cli.numbers import count, positive_float, positive_int

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from finevln.envs.miniworld.generate import DEFAULT_PRESET, PRESETS

    parser.add_argument("--data", required=True, help="data directory written by finevln generate (its train split)")
    parser.add_argument("--budget", default="D100", help="demonstration budget it serves: D30 | D70 | D100 (default D100)")
    parser.add_argument("--out", help="output folder (default DATA/world_model_<BUDGET>)")
    parser.add_argument("--preset", choices=list(PRESETS), default=DEFAULT_PRESET,
                        help="the data preset it is for (finevln generate --preset): embedded and one_room the "
                             "default network; tiny a narrow one-epoch smoke run")
    parser.add_argument("--epochs", type=positive_int, help=">= 1 (default 4)")
    parser.add_argument("--batch-size", type=positive_int, help=">= 1 (default 16)")
    parser.add_argument("--lr", type=positive_float, help="> 0 (default 2e-3)")
    parser.add_argument("--unroll", type=positive_int, help="steps the loss unrolls on its own predictions (default 2)")
    parser.add_argument("--samples-per-epoch", type=count, help="windows drawn per epoch (0 = all, the default)")
    parser.add_argument("--max-episodes", type=count, help="train on the first N episodes of the budget (0 = all)")
    parser.add_argument("--seed", type=count, help=">= 0")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override of the config, e.g. net.context=3 (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_config(args: argparse.Namespace):
    from finevln.core.config import apply_overrides, from_dict
    from finevln.worldmodels.learned.train import PRESETS, WorldModelTrainConfig, data_image_hw

    data = json.loads(json.dumps(PRESETS.get(args.preset, {})))
    hw = data_image_hw(args.data)
    if hw is not None:
        data.setdefault("net", {})["image_hw"] = list(hw)
    flags = {"budget": args.budget, "epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr,
             "unroll": args.unroll, "samples_per_epoch": args.samples_per_epoch, "max_episodes": args.max_episodes, "seed": args.seed}
    data = apply_overrides(data, [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None] + list(args.set))
    return from_dict(WorldModelTrainConfig, data, "world_model")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from finevln.worldmodels.learned.train import train_world_model

    cfg = build_config(args)  # a ConfigError is one line on stderr, exit 2 (finevln.cli.main)
    out = Path(args.out) if args.out else Path(args.data) / f"world_model_{cfg.budget}"
    bar = tqdm(desc=f"train world model {cfg.budget}", unit="step", disable=args.no_progress)

    def progress(step: int, total: int, loss: float) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = step
        bar.set_postfix(l1=f"{loss:.4f}", refresh=False)
        bar.refresh()

    try:
        report = train_world_model(args.data, out, cfg, progress=progress)
    finally:
        bar.close()
    meta = report.meta
    if report.resumed_from_step:
        print(f"resumed from step {report.resumed_from_step}", file=sys.stderr)
    print(json.dumps({"out": str(out), "budget": meta["budget"], "episodes": meta["episodes"],
                      "steps": meta["steps"], "identity": f"learned-wm@{meta['budget']}:{meta['weights_sha256'][:12]}",
                      "epoch_seconds": meta.get("epoch_seconds"), "history": meta.get("history")}, indent=2))
    return 0
