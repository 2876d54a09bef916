"""The experiment runner: train, evaluate and (optionally) diagnose a set of runs, what
``finevln reproduce`` (every experiment of ``experiments/``) and ``finevln demo`` (an experiment
of two rows, two jobs) both run.

A ``RunJob`` is one resolved config with how to evaluate it. ``run_jobs`` runs a list of them:

- in this process (``processes=1``), or in ``processes`` spawned processes with one torch
  thread each (no OpenMP oversubscription; a job that finishes training evaluates while the
  others still train), under one progress bar that follows the runs' ``metrics.csv`` and their
  evaluation's episode files;
- each job under an exclusive, non-blocking lock on its run directory: a process that finds the
  lock taken skips the run (its result is None), so several invocations split the work;
- resumable: training resumes from its last checkpoint (or returns at once when finished),
  evaluation from its episode files, and a diagnosis already written is read back;
- a job with a ``summary`` file merges its row into it under a lock (inside the run lock, so no
  second process enters a run whose row is being written), and a job whose row is already there
  is skipped.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from finevln.core.io import atomic_write_json, atomic_write_text, read_json
from finevln.core.locks import flock

RUN_LOCK = "reproduce.lock"  # the name every earlier runner used: a run one of them holds stays held
METRICS = ("NE", "OS", "SR", "SPL", "nDTW", "sDTW")


@dataclass(frozen=True)
class RunJob:
    """One run: ``config`` (an ``ExperimentConfig`` whose ``output_dir`` is the run directory)
    trained, evaluated on ``eval_split`` of ``data_root`` (``eval_limit`` episodes, None = all;
    ``max_steps`` None = the evaluator's default) and, with ``diagnose`` (a
    ``DiagnoseOptions``), diagnosed. ``summary`` and ``row``: the summary file the finished run's
    row (``row``: the row record with its seed; then the metrics, times, directories) is merged into."""

    label: str  # how the logs name it
    config: Any
    data_root: str
    eval_split: str = "val_unseen"
    eval_workers: int = 1
    eval_limit: int | None = None
    max_steps: int | None = None
    diagnose: Any = None
    summary: str | None = None
    row: dict[str, Any] | None = None

    @property
    def run_dir(self) -> Path:
        return self.config.run_dir()

    @property
    def eval_dir(self) -> Path:
        return self.run_dir / f"eval_{self.eval_split}"


def read_summary(path: str | Path) -> list[dict[str, Any]]:
    return read_json(path) if Path(path).exists() else []


def summary_has(path: str | Path, row: dict[str, Any]) -> bool:
    """Whether ``path`` holds a row with ``row``'s row name and seed."""
    return (row["row"], int(row["seed"])) in {(r["row"], int(r["seed"])) for r in read_summary(path)}


def add_summary_row(summary_path: Path, entry: dict[str, Any],
                    episodes: dict[str, dict[str, float]] | None = None) -> list[dict[str, Any]]:
    """Merge ``entry`` into ``summary_path`` (replacing the same row and seed) under a lock,
    re-reading the file first so rows written by other processes are kept. ``episodes`` (a row
    reused from another table) are copied into this table's ``episodes.jsonl`` as well: the paired
    statistics need them when the run directory is not on this machine."""
    from finevln.eval.report import collect_episodes, run_key, write_episodes

    summary_path = Path(summary_path)
    with flock(summary_path.with_name(summary_path.name + ".lock")):
        if episodes is not None:
            cache = summary_path.with_name("episodes.jsonl")
            cached = collect_episodes([], cache)
            cached[run_key(entry)] = episodes
            write_episodes(cached, cache)
        key = (entry["row"], int(entry["seed"]))
        summary = [r for r in read_summary(summary_path) if (r["row"], int(r["seed"])) != key] + [entry]
        atomic_write_json(summary_path, summary)
    return summary


def train_run(cfg: Any, *, resume: bool = True, wait: bool = False) -> Any:
    """Train ``cfg`` (``finevln.train.loop.train``), or its DAgger rounds when ``dagger.rounds`` > 0,
    each round's learner the previous round's checkpoint acting as at evaluation (``PolicyAgent``,
    on the GPU where training would use one)."""
    if not cfg.dagger.enabled:
        import finevln.train.loop as loop

        return loop.train(cfg, **({} if resume and not wait else {"resume": resume, "wait": wait}))
    import torch

    from finevln.eval.agent import PolicyAgent
    from finevln.train.dagger.rounds import train_dagger

    device = "cuda" if cfg.train.device != "cpu" and torch.cuda.is_available() else "cpu"
    return train_dagger(cfg, lambda checkpoint: PolicyAgent.from_checkpoint(checkpoint, device=device),
                        resume=resume, wait=wait)


def run_job(job: RunJob, threads: int = 0, progress: bool = True,
            log: Callable[[str], None] = print) -> dict[str, Any] | None:
    """Train, evaluate and diagnose ``job`` under its run lock (``threads`` torch threads, 0 =
    leave as is); None when another process holds the lock or the job's row is already in its
    summary. Returns steps, last logged losses, the evaluation's metrics, the times and, when
    diagnosed, the diagnosis."""
    import torch

    import finevln.eval.evaluator as evaluator
    from finevln.eval.evaluator import AgentSpec, EvalSettings

    if threads:
        torch.set_num_threads(threads)
    with flock(job.run_dir / RUN_LOCK, blocking=False) as mine:
        if not mine:
            log(f"{job.label}: {job.run_dir} is being run by another process; skipped here (rerun to collect it)")
            return None
        if job.summary and summary_has(job.summary, job.row):  # another process finished it before the lock
            return None
        log(f"{job.label} -> {job.run_dir}")
        started = time.time()
        result = train_run(job.config)  # resumes, or returns at once when the run is already trained
        trained = time.time()
        metrics = evaluator.evaluate(job.data_root, job.eval_split, job.eval_dir, AgentSpec("checkpoint", str(job.run_dir)),
                                     workers=job.eval_workers, settings=EvalSettings(max_steps=job.max_steps),
                                     limit=job.eval_limit, progress=progress)
        out = {"steps": result.steps, "last": result.last, "results": metrics, "train_seconds": trained - started,
               "eval_seconds": time.time() - trained}
        if job.diagnose is not None:
            out["diagnosis"] = diagnose_job(job)
        if job.summary:
            add_summary_row(Path(job.summary), summary_entry(job, out))
    return out


def diagnose_job(job: RunJob) -> dict[str, Any]:
    """The run's diagnosis against its own evaluation (``eval_dir/diagnose.md``: Markdown, then
    the JSON line); a diagnosis already written is read back, not recomputed."""
    from finevln.eval.convergence import evaluator_closed_loop
    from finevln.eval.diagnose import diagnose

    path = job.eval_dir / "diagnose.md"
    if not path.is_file():
        lines: list[str] = []
        # a convergence curve evaluates the kept checkpoints the way the job evaluates the run
        closed_loop = evaluator_closed_loop(job.data_root, job.eval_split, limit=job.eval_limit, max_steps=job.max_steps,
                                            workers=job.eval_workers)
        diagnose(job.run_dir, job.diagnose, eval_dir=job.eval_dir, floor_split=job.eval_split, emit=lines.append,
                 closed_loop=closed_loop, out_dir=Path(job.run_dir) / "diagnose")
        atomic_write_text(path, "".join(f"{line}\n" for line in lines))
    return json.loads(path.read_text().strip().splitlines()[-1])


def summary_entry(job: RunJob, out: dict[str, Any]) -> dict[str, Any]:
    """The summary row of a finished job: its row record, the metrics, steps, times, where."""
    from finevln.eval.diagnose import headline

    metrics = out["results"]
    entry = {**(job.row or {}), "episodes": metrics["episodes"], **{m: metrics[m] for m in METRICS},
             "episodes_failed": metrics["episodes_failed"], "train_steps": out["steps"],
             "train_seconds": round(out["train_seconds"], 1), "eval_seconds": round(out["eval_seconds"], 1),
             "run_dir": str(job.run_dir), "eval_split": job.eval_split, "eval_dir": str(job.eval_dir)}
    if "diagnosis" in out:
        entry["diagnosis"] = headline(out["diagnosis"])
    return entry


def run_jobs(jobs: list[RunJob], processes: int = 1, progress: bool = True, log: Callable[[str], None] = print,
             on_result: Callable[[RunJob, dict[str, Any]], None] | None = None,
             desc: str = "train + evaluate") -> list[dict[str, Any] | None]:
    """Run ``jobs`` (results in their order; None for a job skipped for another process's lock
    or a finished row): one after the other here when ``processes`` is 1 or there is one job,
    else in ``min(processes, len(jobs))`` spawned processes with one thread each (the jobs' own
    progress bars off, one bar here over all of them). ``on_result(job, result)`` runs here as
    each job finishes. An error in one job is logged when it happens (naming the job) and raised
    once the others have finished."""
    if processes <= 1 or len(jobs) < 2:
        results = []
        for job in jobs:
            results.append(run_job(job, progress=progress, log=log))
            if results[-1] is not None and on_result:
                on_result(job, results[-1])
        return results
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from tqdm.auto import tqdm

    quiet = [replace(j, config=replace(j.config, train=replace(j.config.train, progress=False))) for j in jobs]
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    errors: list[BaseException] = []
    with ProcessPoolExecutor(min(processes, len(jobs)), mp_context=mp.get_context("spawn")) as pool:
        pending = {pool.submit(run_job, job, 1, False, _print): k for k, job in enumerate(quiet)}
        bar = tqdm(total=0, desc=desc, unit="step", dynamic_ncols=True, disable=not progress)
        while pending:
            bar.total, bar.n = progress_units(jobs)
            bar.set_postfix_str("training steps, then evaluation episodes")
            bar.refresh()
            done, _ = wait(pending, timeout=2.0, return_when=FIRST_COMPLETED)
            for f in done:
                k = pending.pop(f)
                results[k] = _finished(jobs[k], f, errors, log, on_result, others=len(pending))
        bar.close()
    if errors:
        raise errors[0]
    return results


def _finished(job: RunJob, future: Any, errors: list[BaseException], log: Callable[[str], None],
              on_result: Callable[[RunJob, dict[str, Any]], None] | None, others: int) -> dict[str, Any] | None:
    """A spawned job's end: its result (``on_result`` called), or its error logged at once, naming
    the job, and kept in ``errors`` to be raised when the ``others`` still running have finished."""
    error = future.exception()
    if error is not None:
        errors.append(error)
        tail = f"; {others} other job(s) go on, the error is raised when they finish" if others else ""
        log(f"{job.label}: failed: {type(error).__name__}: {error}{tail}")
        return None
    result = future.result()
    if result is not None and on_result:
        on_result(job, result)
    return result


def _print(message: str) -> None:
    print(message, flush=True)  # a spawned job's log, on the same terminal as the parent's


def progress_units(jobs: list[RunJob]) -> tuple[int, int]:
    """(total units, units done) over the jobs: training steps (run.json, the last metrics.csv
    row), then evaluation episodes (the lines of the evaluation's episode files)."""
    total = done = 0
    episodes: dict[tuple[str, str, int | None], int] = {}
    for job in jobs:
        key = (job.data_root, job.eval_split, job.eval_limit)
        if key not in episodes:
            episodes[key] = _split_size(*key)
        total += episodes[key]
        d = job.run_dir
        try:
            done += sum(1 for f in job.eval_dir.glob("episodes.rank*.jsonl") for _ in open(f))
        except OSError:
            pass
        try:
            total += int(json.loads((d / "run.json").read_text())["total_steps"])
            with open(d / "metrics.csv") as f:
                last = f.readlines()[-1]
            done += int(last.split(",", 1)[0]) if last[:1].isdigit() else 0
        except (OSError, ValueError, KeyError, IndexError):
            continue
    return total, done


def _split_size(data_root: str, split: str, limit: int | None) -> int:
    from finevln.datasets.reader import open_dataset

    try:
        n = len(open_dataset(data_root, split).episodes)
    except (OSError, ValueError):
        return 0
    return min(n, limit) if limit else n
