"""The controls of the diagnosis on the tiny preset (real training, evaluation and diagnosis):
the convergence curve over the checkpoints ``train.keep_steps`` keeps (teacher-forced NLL against
the action marginal computed from the data, closed-loop SR / OS per checkpoint), the goal-code
control (``data.instruction=goal_code`` read at training and test time), and the view / history
swap reliance with all of these in the diagnosis table of a runner job."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from finevln.core.config import ConfigError, from_dict

REPO = Path(__file__).resolve().parents[2]


def _tiny_cfg(root: Path, out: Path, *extra: str):
    from finevln.cli.demo import TINY_OVERRIDES
    from finevln.train.config import load_experiment

    return load_experiment(REPO / "experiments" / "base_discrete.yaml", [
        f"data.root={root}", f"data.store={root / 'prepared'}", "data.budget=D100", "fine.method=baseline",
        "grounding.pretrain=false", "grounding.cotrain_weight=0", *TINY_OVERRIDES, f"output_dir={out}", "name=t",
        *extra])


def test_convergence_curve_and_the_controls_in_the_diagnosis_table_of_a_runner_job(tiny_pipeline, tmp_path):
    from finevln.eval.diagnose import DiagnoseOptions, diagnosis_table
    from finevln.eval.report import write_report
    from finevln.runner.jobs import RunJob, read_summary, run_jobs
    from finevln.train.sources import build_datasets

    run = tmp_path / "run"
    cfg = _tiny_cfg(tiny_pipeline, run, "train.steps=6", "train.ckpt_every=6", "train.keep_steps=[2,4]")
    job = RunJob("t", cfg, str(tiny_pipeline), eval_split="val_seen", eval_limit=2,
                 diagnose=DiagnoseOptions(samples=400, convergence=True), summary=str(tmp_path / "summary.json"),
                 row={"policy": "discrete", "budget": 100, "method": "baseline", "row": "b", "seed": 0})
    out = run_jobs([job], log=lambda m: None)[0]
    # keep_steps: checkpoints at 2 and 4 besides ckpt_every's 6, none rotated away
    assert sorted(p.name for p in (run / "checkpoints").glob("step_*")) == [f"step_{k:08d}" for k in (2, 4, 6)]
    curve = out["diagnosis"]["convergence"]
    assert [r["step"] for r in curve] == [2, 4, 6]
    assert all(r["episodes"] == 2 and 0 <= r["SR"] <= r["OS"] <= 1 for r in curve)
    assert len({round(r["train_nll"], 9) for r in curve}) == 3  # each point is its own checkpoint
    assert (run / "convergence" / "step_00000002" / "eval_val_seen").is_dir()
    assert not (run / "convergence" / "step_00000006").exists()  # the last one is the run's own evaluation
    # the marginal comes from the data: on every training frame its NLL is the entropy of the frequencies
    train_set, _ = build_datasets(cfg)
    counts = [float(c) for c in train_set.action_counts().tolist()]
    entropy = -sum(c / sum(counts) * math.log(c / sum(counts)) for c in counts if c)
    nll = out["diagnosis"]["action_nll"]
    assert len(train_set) <= 400 and abs(nll["train"]["marginal_nll"] - entropy) < 1e-9
    assert abs(curve[-1]["train_nll"] - nll["train"]["nll"]) < 1e-9  # the final checkpoint is the run's
    # the summary row keeps the controls; the diagnosis table and the report show them
    (row,) = read_summary(tmp_path / "summary.json")
    d = row["diagnosis"]
    for key in ("changed_under_swap", "changed_under_view_swap", "changed_under_history_swap", "train_nll", "val_nll",
                "marginal_nll"):
        assert 0 <= d[key] <= (1 if key.startswith("changed") else 10), key
    assert d["instruction"] == "original" and [r["step"] for r in d["convergence"]] == [2, 4, 6]
    line = diagnosis_table([row]).splitlines()[2]
    assert f"{100 * d['changed_under_view_swap']:.1f}% / {100 * d['changed_under_history_swap']:.1f}%" in line
    assert f"({d['marginal_nll']:.3f})" in line
    assert "## Convergence" in write_report([row], tmp_path / "report", "t").read_text()


def test_the_goal_code_is_what_the_policy_reads_at_training_and_test_time(tiny_pipeline, tmp_path):
    from finevln.backbones import BACKBONES
    from finevln.datasets.reader import open_dataset
    from finevln.eval.agent import PolicyAgent
    from finevln.eval.diagnose import DiagnoseOptions, diagnose, headline
    from finevln.train.loop import train
    from finevln.train.sources import build_datasets

    cfg = _tiny_cfg(tiny_pipeline, tmp_path / "run", "data.instruction=goal_code", "train.steps=2", "train.ckpt_every=2")
    processor = BACKBONES["discrete"].processor(cfg.backbone)
    train_set, val_set = build_datasets(cfg)
    for split, ds in (("train", train_set), ("val_seen", val_set)):
        episodes = {e.episode_id: e for e in open_dataset(tiny_pipeline, split).episodes}
        for i in range(0, len(ds), 7):
            eid = ds.prepared.entries[int(ds.prepared._ep[i])]["episode_id"]
            code = f"Go to the {episodes[eid].landmark_names[-1]}."
            assert ds[i]["instruction_ids"].tolist() == processor.instruction_ids(code)
            assert ds[i]["instruction_ids"].tolist() != ds.prepared[i]["instruction_ids"].tolist()  # not the store's
            assert ds[i]["instruction_mask"].all()
    train(cfg)
    agent = PolicyAgent.from_checkpoint(tmp_path / "run")
    episode = open_dataset(tiny_pipeline, "val_seen").episodes[0]
    agent.reset(episode)
    assert agent.instruction_ids[0].tolist() == processor.instruction_ids(f"Go to the {episode.landmark_names[-1]}.")
    out = diagnose(tmp_path / "run", DiagnoseOptions(samples=60), floor_split="val_seen", emit=lambda line: None)
    assert out["instruction"] == "goal_code" and headline(out)["instruction"] == "goal_code"


def test_goal_code_and_keep_steps_are_checked():
    from types import SimpleNamespace

    from finevln.datasets.instructions import instruction_text
    from finevln.train.config import TrainConfig, load_experiment

    base = REPO / "experiments" / "base_discrete.yaml"
    with pytest.raises(ConfigError, match="control of the baseline"):
        load_experiment(base, ["data.instruction=goal_code"])  # FINE's slots would still read the instruction
    with pytest.raises(ConfigError, match="data.instruction"):
        load_experiment(base, ["data.instruction=goal"])
    with pytest.raises(ConfigError, match="synthetic"):
        load_experiment(REPO / "experiments" / "tiny_discrete.yaml", ["data.instruction=goal_code"])
    with pytest.raises(ValueError, match="landmark_names"):  # R2R-CE episodes name no goal entity
        instruction_text("goal_code", SimpleNamespace(episode_id="r2r-1", instruction="walk", landmark_names=()))
    with pytest.raises(ConfigError, match=r"train.keep_steps\[0\]: must be >= 1"):
        from_dict(TrainConfig, {"keep_steps": [0]}, "train")
    # the options are part of the run key at any value
    from finevln.core.config import run_key

    plain = load_experiment(base, ["fine.method=baseline"])
    assert run_key(plain) == run_key(load_experiment(base, ["fine.method=baseline", "data.instruction=original",
                                                            "train.keep_steps=[]"]))  # their defaults
    assert run_key(plain) != run_key(load_experiment(base, ["fine.method=baseline", "data.instruction=goal_code"]))
