"""``finevln demo`` and ``finevln reproduce --jobs 2`` end to end on the tiny preset (both
through the experiment runner): data, tower, store, baseline and FINE trained side by side in
two processes, both evaluated (and, for the experiment, diagnosed), table and plots written,
and a rerun reuses everything; ``finevln diagnose`` on the demo's run."""

import argparse
import json
import textwrap
from pathlib import Path

import pytest

from finevln.cli.demo import TINY_OVERRIDES as TINY_MODEL

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def tiny_data(tiny_pipeline):
    return tiny_pipeline


def _args(tmp_path, data, **kw):
    base = dict(data=str(data), out=str(tmp_path / "out"), policy="discrete", budget="D100", seed=0,
                workers=2, eval_limit=2, preset="tiny", overrides=[])
    base.update(kw)
    return argparse.Namespace(**base)


def test_demo_runs_the_chain_and_reuses_it(tiny_data, tmp_path, capsys):
    from finevln.cli import demo

    assert demo.run(_args(tmp_path, tiny_data)) == 0
    out = tmp_path / "out"
    results = json.loads((out / "results.json").read_text())
    assert set(results["results"]) == {"baseline", "FINE"}
    for name in ("baseline", "FINE"):
        assert results["results"][name]["episodes"] == 2
        (run,) = (out / "runs").glob(f"{name}-*")  # keyed by the resolved config
        assert (run / "checkpoints" / "latest.json").is_file()
    for png in ("training_curves.png", "sr_spl.png", "trajectories.png"):
        assert (out / png).stat().st_size > 10_000
    table = (out / "results.md").read_text()
    assert "| baseline |" in table and "| FINE |" in table
    stages = results["stage_seconds"]  # each stage's time, in the results and the report
    assert {"generate", "vision_tower", "prepare", "grounding", "training", "evaluation", "total"} <= set(stages)
    assert 0 < stages["training"] < stages["total"] and "| total |" in table
    assert "Outputs in" in capsys.readouterr().out

    assert demo.run(_args(tmp_path, tiny_data)) == 0  # everything cached: data, tower, store, runs, evaluations
    assert "reusing" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["results"] == results["results"]
    assert len(list((out / "runs").iterdir())) == 2  # reused, not retrained under new names

    # ``finevln diagnose`` on the demo's baseline: confusion over the sampled frames, the
    # closed-loop episodes the demo evaluated, the stop-at-start floor
    from finevln.cli import main

    (run,) = (out / "runs").glob("baseline-*")
    assert main(["diagnose", str(run), "--samples", "40"]) == 0
    printed = capsys.readouterr().out
    diag = json.loads(printed.strip().splitlines()[-1])
    assert sum(map(sum, diag["train"]["confusion"])) == 40
    assert 0.0 <= diag["no_false_stop_per_episode"] <= 1.0
    assert diag["closed_loop"]["episodes"] == 2 and diag["closed_loop"]["NE_stop_at_start"] > 0
    assert "| STOP |" in printed
    assert diag["input_reliance"]["as given"]["agreement"] == 1.0 and "| instruction swapped |" in printed


def test_reproduce_with_two_jobs_runs_every_row_once(tiny_data, tmp_path, monkeypatch, capfd):
    from finevln.cli import main

    exp = tmp_path / "experiments" / "tiny_table"
    exp.mkdir(parents=True)
    (exp / "experiment.yaml").write_text("title: tiny\nseeds: [0]\neval_split: val_unseen\neval_workers: 1\neval_limit: 1\n"
                                        "diagnose: {samples: 20}\n")
    base = (tmp_path / "experiments" / "base.yaml")
    base.write_text(textwrap.dedent(f"""\
        name: base
        data: {{source: store, root: {tiny_data}, split: train, val_split: val_seen, budget: D100}}
        train: {{progress: false}}
        """))
    for method in ("baseline", "fine"):
        (exp / f"r_{method}.yaml").write_text(
            f"base: ../base.yaml\nrow: {{policy: discrete, budget: 100, method: {method}}}\nfine: {{method: {method}}}\n")
    monkeypatch.chdir(tmp_path)
    argv = ["reproduce", "tiny_table", *TINY_MODEL, "--experiments", str(tmp_path / "experiments"), "--jobs", "2",
            "--runs", str(tmp_path / "runs")]
    assert main(argv) == 0
    printed = capfd.readouterr().out  # the jobs' logs too (spawned processes write to the same fd)
    for row in ("r_baseline", "r_fine"):  # each run entered (trained and evaluated) by exactly one process
        assert printed.count(f"tiny_table: {row} seed 0 ->") == 1, printed
    rows = json.loads((tmp_path / "results" / "tiny_table" / "summary.json").read_text())
    assert sorted(r["row"] for r in rows) == ["r_baseline", "r_fine"]
    assert all(r["episodes"] == 1 for r in rows)
    assert len({r["run_dir"] for r in rows}) == 2
    report = (tmp_path / "results" / "tiny_table" / "report.md").read_text()
    for r in rows:  # diagnosed against its own evaluation (the experiment's diagnose: section)
        assert (Path(r["eval_dir"]) / "diagnose.md").is_file() and 0 <= r["diagnosis"]["changed_under_swap"] <= 1
        assert f"| {r['row']} |" in report.split("## Diagnosis", 1)[1]
    assert main(argv) == 0  # a rerun finds every row done
    assert len(json.loads((tmp_path / "results" / "tiny_table" / "summary.json").read_text())) == 2
