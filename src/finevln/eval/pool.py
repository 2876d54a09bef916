"""A crash-isolating process pool: independent tasks (the evaluator's episodes) run in worker
processes, and no task is silently dropped.

A task returns ``{"ok": True, "record": ...}`` or ``{"ok": False, "error": "..."}``; an
exception it raises counts as a failure. A worker that crashes (segfault, OOM) breaks its
``ProcessPoolExecutor``, which cannot say which task was at fault: after one, every unfinished
task runs alone in its own pool, where a crash is its own. A failed task is retried up to
``retries`` times; what still fails is returned with its last error, for the caller to record in
``failed.rank<r>.jsonl`` (``write_failed``) and count (``count_failed``).
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any, Callable, Iterable

from finevln.core.io import atomic_write_json

CRASHED = "worker process crashed"


def run_isolated(ids: Iterable[str], task: Callable[..., dict[str, Any]], args: tuple[Any, ...], *,
                 initializer: Callable[..., None], initargs: tuple[Any, ...], workers: int, retries: int,
                 on_done: Callable[[str, Any], None],
                 fatal: tuple[type[BaseException], ...] = ()) -> dict[str, str]:
    """Run ``task(id, *args)`` for every id in up to ``workers`` processes, each set up once by
    ``initializer(*initargs)``; ``task`` must be a module-level function (the pool pickles it by
    name). ``on_done(id, record)`` is called here, in the parent, as each task succeeds. An
    exception of a ``fatal`` type (every task would fail the same way) stops the pool and is
    raised. Returns ``{id: error}`` for the ids that failed ``retries + 1`` times."""
    todo = list(ids)
    attempts = {i: 0 for i in todo}
    failures: dict[str, str] = {}
    done: set[str] = set()

    def failed(i: str, error: str) -> None:
        attempts[i] += 1
        failures[i] = error
        if attempts[i] <= retries:
            todo.append(i)

    isolate = False
    while todo:
        groups = [[i] for i in todo] if isolate else [list(todo)]
        todo = []
        for pending in groups:
            try:
                with ProcessPoolExecutor(max_workers=max(1, min(workers, len(pending))), initializer=initializer,
                                         initargs=initargs) as pool:
                    futures = {pool.submit(task, i, *args): i for i in pending}
                    for fut in as_completed(futures):
                        i = futures[fut]
                        try:
                            res = fut.result()
                        except fatal:
                            pool.shutdown(wait=False, cancel_futures=True)
                            raise
                        except BrokenProcessPool:
                            raise
                        except Exception as e:  # pickling or worker-side failure
                            res = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                        if res["ok"]:
                            on_done(i, res["record"])
                            done.add(i)
                            failures.pop(i, None)
                        else:
                            failed(i, res["error"])
            except BrokenProcessPool:
                unfinished = [i for i in pending if i not in done and i not in todo]
                if not isolate:
                    isolate = True  # nobody is charged yet: rerun each alone
                    todo.extend(unfinished)
                    continue
                for i in unfinished:
                    failed(i, CRASHED)
    return failures


def failed_path(out: Path, rank: int) -> Path:
    return out / f"failed.rank{rank}.jsonl"


def write_failed(out: Path, rank: int, failures: dict[str, str]) -> None:
    """``failed.rank<r>.jsonl``: the episodes of this rank that never succeeded, with their errors."""
    atomic_write_json(failed_path(out, rank), [{"episode_id": k, "error": v} for k, v in failures.items()])


def count_failed(out: Path, world_size: int) -> int:
    """How many episodes every rank's ``failed.rank<r>.jsonl`` lists (an unreadable one: none)."""
    total = 0
    for rank in range(world_size):
        path = failed_path(out, rank)
        if not path.exists():
            continue
        try:
            total += len(json.loads(path.read_text()))
        except json.JSONDecodeError:
            pass
    return total
