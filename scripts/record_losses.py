"""Record every value the trainer logs, step by step, for the embedded defaults, so that a change
to the training loop can be checked to train the same config to the same losses (bit for bit,
on one machine: the numbers of CPU kernels differ across machines).

Runs ``experiments/base_discrete.yaml`` and ``base_continuous.yaml``, each as the baseline
(``fine.method=baseline``) and as FINE, for ``--steps`` steps on a prepared store, with the
grounding co-training as the config sets it (``grounding.pretrain=false``: the pretrained VLM is
not built) and ``train.grad_norm_every=5`` so that the gradient balance runs within the steps.
Every logged value (train and eval) is written as ``float.hex`` to a JSON file, with a SHA-256 of
each run's final weights.

The data root is read through a folder of symbolic links under ``--work`` (the question bank's
own folder is a real one there, so its lock file is written under ``--work``, not into the data);
a missing question bank is an error here, never built.

    OMP_NUM_THREADS=1 PYTHONPATH=src python scripts/record_losses.py --data /work/main/data/embedded \
        --out /tmp/losses_before.json
    python scripts/record_losses.py --compare /tmp/losses_before.json /tmp/losses_after.json

The control and the placebo are FINE's runs with ``--only discrete_fine continuous_fine --set
fine.method=control`` (or ``placebo``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

RUNS = {f"{policy}_{method}": (f"base_{policy}.yaml", [f"fine.method={method}"])
        for policy in ("discrete", "continuous") for method in ("baseline", "fine")}


def data_view(data: Path, work: Path) -> Path:
    """``work/data``: links to every entry of ``data``; the question banks' folders are real ones
    holding links to their two files, so a lock taken on a bank is taken under ``work``."""
    view = work / "data"
    view.mkdir(parents=True, exist_ok=True)
    for entry in data.iterdir():
        if entry.name == "grounding_bank":
            for bank in entry.iterdir():
                (view / entry.name / bank.name).mkdir(parents=True, exist_ok=True)
                for f in bank.iterdir():
                    if not f.name.startswith(".") and not (view / entry.name / bank.name / f.name).exists():
                        (view / entry.name / bank.name / f.name).symlink_to(f)
        elif not (view / entry.name).exists():
            (view / entry.name).symlink_to(entry)
    return view


def weights_digest(checkpoint: Path) -> str:
    import torch
    from safetensors.torch import load_file

    state = load_file(str(checkpoint / "model.safetensors"))
    digest = hashlib.sha256()
    for key in sorted(state):
        digest.update(key.encode())
        digest.update(state[key].contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def record(args: argparse.Namespace) -> dict:
    import finevln.qa_pretraining.pretrain as pretrain
    import finevln.train.logger as logger
    from finevln.train.config import load_experiment
    from finevln.train.loop import train

    def no_building(*_a, **_k):
        raise SystemExit("record_losses: the question bank of this config is not in the data root; it is not built here")

    pretrain.build_bank = no_building
    logged: list[tuple[str, int, dict]] = []
    original_log = logger.RunLogger.log

    def log(self, step, values, prefix="train"):
        logged.append((prefix, step, {k: (float(v).hex() if isinstance(v, float) else v) for k, v in values.items()
                                      if k != "samples_per_s"}))
        return original_log(self, step, values, prefix)

    logger.RunLogger.log = log
    work = Path(args.work or tempfile.mkdtemp(prefix="record_losses_"))
    view = data_view(Path(args.data).resolve(), work)
    experiments = Path(sys.modules["finevln"].__file__).parent / "resources" / "experiments"  # the code's own configs
    out: dict = {"finevln": str(Path(sys.modules["finevln"].__file__).parent), "steps": args.steps, "runs": {}}
    for name, (config, overrides) in RUNS.items():
        if args.only and name not in args.only:
            continue
        logged.clear()
        cfg = load_experiment(experiments / config, [
            *overrides, f"data.root={view}", f"data.store={view / 'prepared'}", "grounding.pretrain=false",
            f"train.steps={args.steps}", "train.grad_norm_every=5", "train.log_every=1", f"train.ckpt_every={args.steps}",
            "train.progress=false", f"output_dir={work / 'runs' / name}", *args.set])
        result = train(cfg, resume=False)
        out["runs"][name] = {"cotrain_weight": cfg.grounding.cotrain_weight,
                             "train": [v | {"step": s} for p, s, v in logged if p == "train"],
                             "eval": [v | {"step": s} for p, s, v in logged if p != "train"],
                             "weights_sha256": weights_digest(result.checkpoint)}
        print(f"{name}: {len(out['runs'][name]['train'])} steps logged, final loss "
              f"{float.fromhex(out['runs'][name]['train'][-1]['loss']):.6f}", flush=True)
    logger.RunLogger.log = original_log
    return out


def compare(a_path: str, b_path: str) -> int:
    """0 when every run's logged values and final weights agree exactly; else 1, naming the first
    difference of each run (a key only one side logs counts as a difference)."""
    a, b = json.loads(Path(a_path).read_text()), json.loads(Path(b_path).read_text())
    status = 0
    for name in sorted(set(a["runs"]) | set(b["runs"])):
        ra, rb = a["runs"].get(name), b["runs"].get(name)
        if ra is None or rb is None:
            print(f"{name}: only in {'the second' if ra is None else 'the first'} file")
            status = 1
            continue
        problems = []
        for part in ("train", "eval"):
            if len(ra[part]) != len(rb[part]):
                problems.append(f"{part}: {len(ra[part])} vs {len(rb[part])} rows")
                continue
            for row_a, row_b in zip(ra[part], rb[part]):
                keys = set(row_a) | set(row_b)
                diff = sorted(k for k in keys if row_a.get(k) != row_b.get(k))
                if diff:
                    k = diff[0]
                    problems.append(f"{part} step {row_a['step']}: {len(diff)} differ, e.g. {k}: {row_a.get(k)} vs {row_b.get(k)}")
                    break
        if ra["weights_sha256"] != rb["weights_sha256"]:
            problems.append("final weights differ")
        n_values = sum(len(r) - 1 for r in ra["train"] + ra["eval"])
        print(f"{name}: " + ("; ".join(problems) if problems else
                            f"identical ({len(ra['train'])} steps, {n_values} logged values, final weights)"))
        status |= bool(problems)
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default="data/embedded", help="the data root (read only)")
    parser.add_argument("--out", help="the JSON file to write")
    parser.add_argument("--work", help="folder for the runs and the data view (default: a new temporary one)")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--only", nargs="*", choices=sorted(RUNS), help="record only these runs")
    parser.add_argument("--set", action="append", default=[], help="one more config override (repeatable)")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two recordings instead")
    args = parser.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        parser.error("--out is required when recording")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    out = record(args)
    from finevln.core.io import atomic_write_json

    atomic_write_json(Path(args.out), out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
