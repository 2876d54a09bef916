"""The output-directory lock: a second process is refused with the holder's pid, ``wait``
blocks until the holder is done, and a lock left by a ``kill -9``-ed process is taken over."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from finevln.core.locks import LockedError, output_lock, read_holder

HOLDER = textwrap.dedent("""
    import sys, time
    from finevln.core.locks import output_lock
    with output_lock(sys.argv[1], "finevln train holder.yaml"):
        print("held", flush=True)
        time.sleep(60)
""")


def _hold(out: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ})
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_second_process_is_refused_naming_the_holder_pid(tmp_path):
    proc = _hold(tmp_path / "run")
    try:
        with pytest.raises(LockedError, match=rf"pid {proc.pid}\b.*finevln train holder.yaml|finevln train holder.yaml.*pid {proc.pid}\b"):
            with output_lock(tmp_path / "run", "finevln train other.yaml"):
                pass
    finally:
        proc.kill()
        proc.wait()


def test_stale_lock_of_a_killed_process_is_taken_over(tmp_path):
    proc = _hold(tmp_path / "run")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert read_holder(tmp_path / "run" / ".finevln.lock")["pid"] == proc.pid  # the file still names the dead pid
    said = []
    with output_lock(tmp_path / "run", "finevln eval", log=said.append):
        assert read_holder(tmp_path / "run" / ".finevln.lock")["pid"] == os.getpid()
    assert said and f"pid {proc.pid}" in said[0] and "stale" in said[0]


def test_wait_blocks_until_the_holder_finishes(tmp_path):
    entered = []
    release = threading.Event()

    def holder():
        with output_lock(tmp_path / "run", "first"):
            entered.append("first")
            release.wait(10)

    t = threading.Thread(target=holder)
    t.start()
    while not entered:
        time.sleep(0.01)
    threading.Timer(0.3, release.set).start()
    started = time.monotonic()
    with output_lock(tmp_path / "run", "second", wait=True, poll_s=0.05):
        waited = time.monotonic() - started
    t.join()
    assert waited >= 0.25
