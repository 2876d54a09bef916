"""The experiment runner on stand-in training and evaluation (the real ones run end to end in
tests/cli/test_demo.py): a finished row is skipped, an unfinished one runs (training and
evaluation resume on their own), a run another process holds is left to it, rows are merged
into the summary, a written diagnosis is read back, and the progress bar's units follow the
run's files."""

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest

from finevln.core.io import read_json
from finevln.core.locks import flock
from finevln.runner.jobs import RUN_LOCK, RunJob, progress_units, run_jobs
from finevln.train.config import ExperimentConfig

METRICS = {"episodes": 2, "NE": 3.0, "OS": 0.5, "SR": 0.5, "SPL": 0.4, "nDTW": 0.6, "sDTW": 0.3, "episodes_failed": 0}


@pytest.fixture
def calls(monkeypatch):
    """Stand-ins for ``train`` and ``evaluate`` that record which runs they were called on."""
    import finevln.eval.evaluator as evaluator
    import finevln.train.loop as loop

    seen = {"train": [], "evaluate": []}

    def train(cfg):
        seen["train"].append(cfg.run_dir().name)
        return SimpleNamespace(steps=7, last={"L_action": 1.0}, run_dir=cfg.run_dir())

    def evaluate(data_root, split, out_dir, spec, **kw):
        seen["evaluate"].append((Path(out_dir).parent.name, split, kw["limit"]))
        return dict(METRICS)

    monkeypatch.setattr(loop, "train", train)
    monkeypatch.setattr(evaluator, "evaluate", evaluate)
    return seen


def _job(tmp_path, name, seed=0, **kw):
    cfg = replace(ExperimentConfig(), output_dir=str(tmp_path / "runs" / name))
    return RunJob(f"t: {name} seed {seed}", cfg, str(tmp_path / "data"), eval_split="val_seen", eval_limit=2,
                  summary=str(tmp_path / "results" / "summary.json"),
                  row={"policy": "discrete", "budget": 70, "method": name, "row": name, "seed": seed}, **kw)


def test_finished_rows_are_skipped_and_the_others_run_once(tmp_path, calls):
    jobs = [_job(tmp_path, "a"), _job(tmp_path, "b")]
    finished = []
    outs = run_jobs(jobs, log=lambda m: None, on_result=lambda job, out: finished.append(job.row["row"]))
    assert [o["steps"] for o in outs] == [7, 7] and finished == ["a", "b"]
    assert calls["train"] == ["a", "b"] and calls["evaluate"] == [("a", "val_seen", 2), ("b", "val_seen", 2)]
    rows = read_json(tmp_path / "results" / "summary.json")
    assert [(r["row"], r["seed"], r["SR"], r["train_steps"]) for r in rows] == [("a", 0, 0.5, 7), ("b", 0, 0.5, 7)]
    assert rows[0]["eval_dir"] == str(tmp_path / "runs" / "a" / "eval_val_seen") and "diagnosis" not in rows[0]

    # a rerun: both rows are in the summary, nothing is trained or evaluated again; a new seed runs
    assert run_jobs([*jobs, _job(tmp_path, "a", seed=1)], log=lambda m: None)[:2] == [None, None]
    assert calls["train"] == ["a", "b", "a"]
    assert len(read_json(tmp_path / "results" / "summary.json")) == 3


def test_a_run_another_process_holds_is_left_to_it(tmp_path, calls):
    job = _job(tmp_path, "a")
    said = []
    with flock(job.run_dir / RUN_LOCK, blocking=False) as held:  # another open file: another holder
        assert held
        assert run_jobs([job], log=said.append) == [None]
    assert calls["train"] == [] and "being run by another process" in said[0]
    assert not (tmp_path / "results" / "summary.json").exists()
    assert run_jobs([job], log=said.append)[0]["steps"] == 7  # the lock is free again: it runs here
    assert said[-1] == f"t: a seed 0 -> {job.run_dir}"


def test_a_written_diagnosis_is_read_back_into_the_summary_row(tmp_path, calls, monkeypatch):
    import finevln.eval.diagnose as diagnose
    from finevln.eval.diagnose import DiagnoseOptions

    job = _job(tmp_path, "a", diagnose=DiagnoseOptions(samples=10))
    found = {"input_reliance": {"as given": {"accuracy": 0.5, "nll": 1.0, "agreement": 1.0},
                                "instruction swapped": {"accuracy": 0.4, "nll": 1.5, "agreement": 0.9}}}
    job.eval_dir.mkdir(parents=True)
    (job.eval_dir / "diagnose.md").write_text("## input reliance\n\n" + json.dumps(found) + "\n")

    def refuse(*a, **k):
        raise AssertionError("a diagnosis already written must not be recomputed")

    monkeypatch.setattr(diagnose, "diagnose", refuse)
    (out,) = run_jobs([job], log=lambda m: None)
    assert out["diagnosis"] == found
    (row,) = read_json(tmp_path / "results" / "summary.json")
    assert abs(row["diagnosis"]["changed_under_swap"] - 0.1) < 1e-12 and row["diagnosis"]["nll_rise"] == 0.5


def test_a_diagnosis_is_written_next_to_its_evaluation(tmp_path, calls, monkeypatch):
    import finevln.eval.diagnose as diagnose
    from finevln.eval.diagnose import DiagnoseOptions

    def fake(run, options, *, eval_dir, floor_split, emit, closed_loop, out_dir):
        assert (Path(eval_dir), floor_split, options.samples) == (Path(run) / "eval_val_seen", "val_seen", 10)
        assert callable(closed_loop)  # how a convergence curve evaluates the kept checkpoints
        assert Path(out_dir) == Path(run) / "diagnose"  # the per-frame swaps the viewer reads
        emit("## a table\n")
        emit(json.dumps({"run": str(run)}))
        return {"run": str(run)}

    monkeypatch.setattr(diagnose, "diagnose", fake)
    job = _job(tmp_path, "a", diagnose=DiagnoseOptions(samples=10))
    assert run_jobs([job], log=lambda m: None)[0]["diagnosis"] == {"run": str(job.run_dir)}
    assert (job.eval_dir / "diagnose.md").read_text() == f'## a table\n\n{{"run": "{job.run_dir}"}}\n'


def test_an_error_in_one_job_is_raised(tmp_path, calls, monkeypatch):
    import finevln.train.loop as loop

    monkeypatch.setattr(loop, "train", lambda cfg: (_ for _ in ()).throw(ValueError("bad store")))
    with pytest.raises(ValueError, match="bad store"):
        run_jobs([_job(tmp_path, "a")], log=lambda m: None)


def test_progress_units_count_training_steps_then_evaluation_episodes(tmp_path, monkeypatch):
    import finevln.runner.jobs as runner

    monkeypatch.setattr(runner, "_split_size", lambda root, split, limit: 2)
    job = _job(tmp_path, "a")
    assert progress_units([job]) == (2, 0)  # nothing written yet: the episodes only
    job.run_dir.mkdir(parents=True)
    (job.run_dir / "run.json").write_text(json.dumps({"total_steps": 10}))
    (job.run_dir / "metrics.csv").write_text("step,L_action\n4,1.0\n")
    assert progress_units([job]) == (12, 4)
    job.eval_dir.mkdir()
    (job.eval_dir / "episodes.rank0.jsonl").write_text('{"episode_id": "e1"}\n')
    (job.run_dir / "metrics.csv").write_text("step,L_action\n4,1.0\n10,0.5\n")
    assert progress_units([job]) == (12, 11)


def test_a_spawned_job_s_error_is_logged_when_it_happens(tmp_path):
    """With several processes a failed job's error waits for the others; it is logged at once,
    naming the job, so a long run does not hide it for hours."""
    from concurrent.futures import Future

    from finevln.runner.jobs import _finished

    failed, ok = Future(), Future()
    failed.set_exception(ValueError("bad store"))
    ok.set_result({"steps": 7})
    errors, said, finished = [], [], []
    job = _job(tmp_path, "a")
    assert _finished(job, failed, errors, said.append, lambda j, out: finished.append(out), others=1) is None
    assert [str(e) for e in errors] == ["bad store"] and finished == []
    assert said == ["t: a seed 0: failed: ValueError: bad store; 1 other job(s) go on, "
                    "the error is raised when they finish"]
    assert _finished(job, ok, errors, said.append, lambda j, out: finished.append(out), others=0) == {"steps": 7}
    assert finished == [{"steps": 7}] and len(said) == 1
