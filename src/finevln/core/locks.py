"""Exclusive locks on files and output directories, with ``flock``.

``flock`` locks belong to the open file: the kernel drops them when the holding process exits
for any reason (``kill -9`` included), so a lock left by a killed process is never really
held. The lock file also records the holder's pid and command, so a second process is told
who holds the lock, and a lock file whose recorded pid is gone is reported as stale and taken
over (the flock itself is already free).

``output_lock(dir, "train")`` is what ``train``, ``eval`` and unsharded ``prepare`` take on
their output directory; ``reproduce`` uses ``flock`` on its run and summary locks.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from pathlib import Path
from typing import Callable, Iterator

from finevln.core.errors import FinevlnError

LOCK_NAME = ".finevln.lock"


def rank_lock_name(rank: int) -> str:
    """Rank 0 (and a single process) holds ``.finevln.lock``; under torchrun each further rank
    holds its own, so two launches of the same job collide rank by rank."""
    return LOCK_NAME if rank == 0 else f".finevln.rank{rank}.lock"


class LockedError(FinevlnError):
    """Another live process holds the output directory's lock."""


@contextlib.contextmanager
def flock(path: str | os.PathLike, blocking: bool = True) -> Iterator[bool]:
    """An exclusive ``flock`` on ``path`` (created if missing): yields True once held, or,
    with ``blocking=False``, False at once when another process holds it (released when the
    block ends or the process dies)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def read_holder(lock_path: Path) -> dict:
    try:
        return json.loads(lock_path.read_text() or "{}")
    except (OSError, ValueError):
        return {}


@contextlib.contextmanager
def output_lock(out_dir: str | os.PathLike, command: str, *, wait: bool = False, name: str = LOCK_NAME,
                poll_s: float = 0.5, log: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold ``out_dir/<name>`` exclusively for the block. Without ``wait`` a second process
    gets a ``LockedError`` naming the holder's pid and command; with ``wait`` it blocks until
    the holder finishes. A lock file left by a dead process is taken over (and ``log`` told)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lock_path = out / name
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not wait:
                    holder = read_holder(lock_path)
                    raise LockedError(
                        f"{out}: in use by {holder.get('command', 'another finevln command')} "
                        f"(pid {holder.get('pid', '?')}); wait for it to finish, or rerun with --wait") from None
                time.sleep(poll_s)
        old = read_holder(lock_path)
        pid = old.get("pid")
        if isinstance(pid, int) and pid != os.getpid() and not _pid_alive(pid) and log is not None:
            log(f"{lock_path}: stale lock of pid {pid} ({old.get('command', '?')}), which is gone; taken over")
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "command": command, "since": time.time()}).encode(), 0)
        try:
            yield lock_path
        finally:
            os.ftruncate(fd, 0)  # an empty file: nobody holds it
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
