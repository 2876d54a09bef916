"""The crash-isolating pool: a failing task is retried, then returned with its error; a fatal
error stops the pool; ``failed.rank<r>.jsonl`` is written and counted."""

import pytest

from finevln.eval.pool import count_failed, run_isolated, write_failed


def _nothing() -> None:
    pass


def _flaky(task_id: str, marker_dir: str) -> dict:
    from pathlib import Path

    marker = Path(marker_dir) / task_id
    if task_id == "never":
        return {"ok": False, "error": "ValueError: never works"}
    if task_id == "fatal":
        raise KeyError("fatal")
    if not marker.exists():  # fails the first time only
        marker.write_text("x")
        return {"ok": False, "error": "first try"}
    return {"ok": True, "record": task_id.upper()}


def test_failed_task_is_retried_then_reported(tmp_path):
    done = {}
    failures = run_isolated(["a", "never"], _flaky, (str(tmp_path),), initializer=_nothing, initargs=(),
                            workers=2, retries=1, on_done=done.__setitem__)
    assert done == {"a": "A"} and failures == {"never": "ValueError: never works"}
    write_failed(tmp_path, 1, failures)
    assert count_failed(tmp_path, 2) == 1  # rank 0 wrote nothing


def test_fatal_error_stops_the_pool(tmp_path):
    with pytest.raises(KeyError):
        run_isolated(["fatal"], _flaky, (str(tmp_path),), initializer=_nothing, initargs=(), workers=1,
                     retries=3, on_done=lambda *_: None, fatal=(KeyError,))
