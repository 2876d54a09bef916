"""Training throughput of baseline vs FINE on both embedded policies, at the embedded default
size (experiments/base_discrete.yaml, base_continuous.yaml), measured side by side in one run.

For each policy one worker process builds baseline and FINE and times ``--steps`` full
training steps of each (loader, forward, Eq. (total), backward, clip, AdamW), interleaved so
that load changes on a shared machine hit both alike (median step time). On a CPU the clock is
the process's CPU time (``--clock auto``; ``wall`` overrides), so other jobs that deschedule this
one inflate neither method's steps; on a GPU it is wall time. Peak memory comes
from a fresh process per method (CPU: peak RSS; GPU: ``torch.cuda.max_memory_allocated``). Batches come from a prepared store (``--store DIR``:
real targets, the loader's collate included) or, without one, are random batches with the
store's shapes (labelled so in the output). The FINE / baseline ratio is per policy.

``fine_over_baseline.<policy>.throughput`` is FINE's own cost: both steps without the grounding
co-training. Where the config co-trains the grounding questions (``grounding.cotrain_weight``, on
in the embedded default), the step ``finevln train`` runs also answers ``cotrain_batch`` questions
of the training houses' bank each step, for both methods alike, which adds the same time to both
and so raises the ratio without making FINE cheaper: that step is timed too
(``throughput_with_cotrain``; the bank is read from the store's data root, built there if missing;
the question answering costs the same with or without the grounding-pretrained weights, so they
are not loaded). ``--cotrain off`` times FINE's own cost alone. Without ``--store`` (and no
``data/embedded/prepared`` of ``finevln demo``) there is no bank: co-training is off.
FINE also measures its terms' gradient norms into the backbone every ``train.grad_norm_every``
steps (an extra backward per term, the gradient balance); two such steps are timed after the
others and their extra cost is spread over the period, so ``step_ms`` is the amortised step
(``plain_step_ms`` the median of the ordinary ones).

Without ``--store`` the benchmark reads ``data/embedded/prepared`` where ``finevln demo`` built it
(real batches), else random batches. The worker processes keep freed memory in glibc's heap
(``KEEP_FREED_MEMORY``): by default glibc hands large freed blocks back to the kernel, so the next
step page-faults them in afresh (kernel time the CPU clock counts), and two models stepping in
turn in one process, the larger one's buffers never fitting the blocks the smaller one freed, do
so far more than one model training alone; both methods run under the same setting.

Prints a Markdown table, then one JSON line with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIGS = {"discrete": REPO / "experiments" / "base_discrete.yaml",
           "continuous": REPO / "experiments" / "base_continuous.yaml"}
METHODS = {"baseline": ["fine.method=baseline"], "fine": ["fine.method=fine"]}
DEMO_STORE = REPO / "data" / "embedded" / "prepared"
# glibc malloc: blocks up to 32 MB from the heap (not mmap), and the heap's free top never trimmed
KEEP_FREED_MEMORY = {"MALLOC_MMAP_THRESHOLD_": str(32 * 2**20), "MALLOC_TRIM_THRESHOLD_": str(2**40)}


def clock_name(args: argparse.Namespace, device) -> str:
    """``wall`` on a GPU (its kernels run outside the process's CPU time); on a CPU, ``cpu`` =
    the process's CPU time, which a shared machine's other jobs do not inflate by descheduling
    this one (they still share caches and memory bandwidth), unless ``--clock wall``."""
    if args.clock != "auto":
        return args.clock
    return "wall" if device.type == "cuda" else "cpu"


def setup(policy: str, method: str, args: argparse.Namespace, cotrain_on: bool):
    """(one training step as a closure, trainable params, device, data source) for a method;
    ``cotrain_on``: with the config's grounding co-training (needs ``--store``)."""
    import torch

    from finevln.train.config import load_experiment
    from finevln.core.batch import DataDims
    from finevln.train.sources.base import random_nav_batch
    from finevln.train.distributed import DistInfo
    from finevln.train.loop import StepParts, autocast_for, build_optimizer, make_policy, train_step
    from finevln.train.objectives import ObjectiveSetup, build_objectives, clip_limit, objective_names, parameter_groups

    overrides = [*args.set, *METHODS[method], f"train.batch_size={args.batch_size}", f"train.device={args.device}"]
    if args.store:
        overrides.append(f"data.root={Path(args.store).resolve().parent}")
    cfg = load_experiment(CONFIGS[policy], overrides)
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()) else "cpu")
    if args.store:
        from finevln.train.sources.store import PreparedDataset, collate

        ds = PreparedDataset(args.store, "train", num_slots=cfg.fine.num_slots, history=cfg.backbone.vlm.history_frames,
                             chunk=cfg.chunk, with_fine=method == "fine")
        dims, n = ds.data_dims, len(ds)

        def batch_at(k: int):  # the loader runs inside the timed step, as in training
            return collate([ds[(k * args.batch_size + i) % n] for i in range(args.batch_size)])
        source = f"prepared store {args.store}"
    else:
        dims = DataDims(feature_dim=128, grid_hw=(8, 8), text_dim=384, semantic_dim=128, geometric_dim=16,
                        num_slots=cfg.fine.num_slots, history_frames=cfg.backbone.vlm.history_frames, chunk=cfg.chunk,
                        has_fine_targets=True)
        ready = [random_nav_batch(dims, args.batch_size, instruction_tokens=32, vocab=30522,
                                  with_fine=method == "fine", seed=k) for k in range(4)]
        for b in ready:  # the embedded default's instructions name 1-2 landmarks: slots 0-1 of S = 10
            b.landmark_valid[:] = False
            b.landmark_valid[:, :2] = True

        def batch_at(k: int):
            return ready[k % len(ready)]
        source = "random batches with the store's shapes (no --store given)"
    torch.manual_seed(0)
    model = make_policy(cfg, dims).to(device)
    info = DistInfo(0, 1, 0, device)
    total = args.warmup + args.steps
    # the objectives finevln train builds for the config (Eq. (total) with FINE's schedule, the
    # co-training where on); timing only: the co-training's pretrained answer head changes no
    # cost, so it is not loaded (or built)
    names = [n for n in objective_names(cfg) if cotrain_on or n != "grounding_cotrain"]
    objectives = build_objectives(model, ObjectiveSetup(cfg, info, total, log=lambda *_: None), names)
    optimizer = build_optimizer(model, cfg, device, parameter_groups(objectives))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    parts = StepParts(model=model, optimizer=optimizer, scheduler=scheduler, objectives=objectives, info=info,
                      autocast=autocast_for(cfg, device), grad_clip=clip_limit(cfg))

    clock = time.perf_counter if clock_name(args, device) == "wall" else time.process_time

    def step(k: int) -> tuple[float, float]:
        """(loader seconds, compute seconds) of one training step, on the benchmark's clock."""
        start = clock()
        batch = batch_at(k).to(device)
        loaded = clock()
        train_step(parts, batch, k)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return loaded - start, clock() - loaded

    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return step, params, device, source, model.num_fine_tokens


def load_cfg(policy: str, args: argparse.Namespace):
    from finevln.train.config import load_experiment

    return load_experiment(CONFIGS[policy], list(args.set))


def cotrain_modes(cfg, args: argparse.Namespace) -> list[bool]:
    """The co-training settings to time for a policy's config: without it (first; its ratio is
    ``throughput``, FINE's own cost) and, where the config co-trains, also with it."""
    on = bool(args.store) and args.cotrain == "config" and cfg.grounding.cotrain_weight > 0
    return [False, True] if on else [False]


def speed_worker(policy: str, args: argparse.Namespace) -> list[dict]:
    """Both methods in one process, steps interleaved (baseline, FINE, baseline, ...; with and
    without co-training where the config co-trains), so load changes on a shared machine hit
    all alike; the median step time is reported."""
    import statistics

    import torch

    torch.set_num_threads(args.threads)
    cfg = load_cfg(policy, args)
    runs = {(m, co): setup(policy, m, args, co) for co in cotrain_modes(cfg, args) for m in METHODS}
    times: dict[tuple[str, bool], list[tuple[float, float]]] = {key: [] for key in runs}
    for k in range(args.warmup + args.steps):
        for key, (step, *_rest) in runs.items():
            t = step(k)
            if k >= args.warmup:
                times[key].append(t)
    # FINE measures its terms' gradient norms into the backbone every train.grad_norm_every steps
    # (an extra backward per term): time two such steps and spread their extra cost over the period
    every = int(cfg.train.grad_norm_every)
    measured: dict[tuple[str, bool], float] = {}
    if every:
        for key, (step, *_rest) in runs.items():
            measured[key] = statistics.median(sum(step(every * j)) for j in (1, 2))
    out = []
    for (m, co), (_step, params, device, source, tokens) in runs.items():
        plain_step = statistics.median(a + b for a, b in times[(m, co)])
        med = plain_step + (max(0.0, measured[(m, co)] - plain_step) / every if every else 0.0)
        out.append({"policy": policy, "method": m, "cotrain": co, "samples_per_s": args.batch_size / med,
                    "step_ms": 1000 * med, "plain_step_ms": 1000 * plain_step,
                    "gradient_norm_step_ms": 1000 * measured[(m, co)] if every else None,
                    "loader_ms": 1000 * statistics.median(a for a, _ in times[(m, co)]),
                    "compute_ms": 1000 * statistics.median(b for _, b in times[(m, co)]),
                    "trainable_params": params, "device": str(device), "source": source, "fine_tokens": tokens,
                    "clock": clock_name(args, device)})
    return out


def memory_worker(policy: str, method: str, args: argparse.Namespace) -> dict:
    """Peak memory of one method alone (a fresh process: CPU peak RSS, or CUDA peak allocated)."""
    import torch

    torch.set_num_threads(args.threads)
    step, *_ = setup(policy, method, args, cotrain_modes(load_cfg(policy, args), args)[-1])
    if torch.cuda.is_available() and args.device != "cpu":
        torch.cuda.reset_peak_memory_stats()
    for k in range(2):
        step(k)
    if torch.cuda.is_available() and args.device != "cpu":
        peak = torch.cuda.max_memory_allocated()
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"policy": policy, "method": method, "peak_mem_mb": peak / 2**20}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--store", default=None, help="prepared store directory (default: data/embedded/prepared "
                        "where finevln demo built it, else random batches)")
    parser.add_argument("--policies", default="discrete,continuous")
    parser.add_argument("--cotrain", default="config", choices=["config", "off"],
                        help="config = the step the config trains (grounding co-training where it sets "
                             "grounding.cotrain_weight > 0, needs --store; also timed without); off = never")
    parser.add_argument("--clock", default="auto", choices=["auto", "cpu", "wall"],
                        help="step timer: auto = CPU time of the process on a CPU (robust to other jobs on a shared "
                             "machine; use one thread), wall time on a GPU")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="override a field of both policies' configs (repeatable), e.g. "
                             "--set backbone.vlm.hidden_size=256")
    parser.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        kind, *rest = args.worker
        print(json.dumps(speed_worker(rest[0], args) if kind == "speed" else memory_worker(rest[0], rest[1], args)))
        return 0
    if args.store is None and (DEMO_STORE / "train" / "manifest.json").exists():
        args.store = str(DEMO_STORE)
    env = {**KEEP_FREED_MEMORY, **os.environ, "OMP_NUM_THREADS": str(args.threads)}
    common = ["--steps", str(args.steps), "--warmup", str(args.warmup), "--batch-size", str(args.batch_size),
              "--threads", str(args.threads), "--device", args.device, "--clock", args.clock,
              "--cotrain", args.cotrain] + (["--store", args.store] if args.store else []) \
        + [f"--set={o}" for o in args.set]

    def run(*worker: str):
        out = subprocess.run([sys.executable, __file__, "--worker", *worker, *common], env=env, capture_output=True,
                             text=True)
        if out.returncode != 0:
            raise SystemExit(out.stderr[-3000:])
        return json.loads(out.stdout.strip().splitlines()[-1])

    rows = []
    for policy in args.policies.split(","):
        speed = run("speed", policy)
        memory = {m: run("memory", policy, m) for m in METHODS}  # with the config's co-training setting
        for r in speed:
            r.update(memory[r["method"]])
        rows += speed
    by = {(r["policy"], r["method"], r["cotrain"]): r for r in rows}
    print(f"Training throughput, batch {args.batch_size}, {rows[0]['device']}, {args.threads} threads, median of "
          f"{args.steps} interleaved steps per method, {rows[0]['clock']} clock; data: {rows[0]['source']}\n")
    print("| policy | method | grounding co-training | FINE tokens | trainable params | samples/s | step (ms) | loader (ms) | "
          "compute (ms) | peak memory (MB) | FINE / baseline |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    ratios: dict[str, dict[str, float]] = {}
    for (policy, method, co), r in by.items():
        base = by[(policy, "baseline", co)]
        ratio = r["samples_per_s"] / base["samples_per_s"]
        if method == "fine":
            entry = ratios.setdefault(policy, {})
            if co:
                entry["throughput_with_cotrain"] = ratio
            else:  # FINE's own cost: the headline
                entry.update(throughput=ratio, peak_memory=r["peak_mem_mb"] / base["peak_mem_mb"])
        print(f"| {policy} | {method} | {'on' if co else 'off'} | {r['fine_tokens']} | {r['trainable_params']:,} | "
              f"{r['samples_per_s']:.1f} | {r['step_ms']:.0f} | {r['loader_ms']:.0f} | {r['compute_ms']:.0f} | "
              f"{r['peak_mem_mb']:.0f} | {ratio:.3f} |")
    print("\n(FINE / baseline without co-training = fine_over_baseline.<policy>.throughput, FINE's own cost; peak "
          "memory: with the config's co-training where it has one; trainable params exclude the co-training answer head)")
    print()
    print(json.dumps({"benchmark": "train_throughput", "batch_size": args.batch_size, "threads": args.threads,
                      "rows": rows, "fine_over_baseline": ratios}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
