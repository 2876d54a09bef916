"""The evaluator: expert replay scores SR = 1, resumption skips finished episodes, a crashed
worker's episodes are retried and never silently dropped, ranks shard by scene."""

import json
import os
from pathlib import Path

import pytest

from finevln.eval import evaluator
from finevln.eval.evaluator import AgentSpec, EvalSettings, evaluate, read_progress, shard_episodes

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset

    root = tmp_path_factory.mktemp("evaldata")
    generate_dataset(root, GenerateConfig.tiny(val_unseen_episodes_per_house=3), progress=False)
    return root


def test_expert_scores_success(tiny_root, tmp_path):
    summary = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, progress=False)
    assert summary["episodes"] == 3 and summary["episodes_failed"] == 0
    assert summary["SR"] == 1.0 and summary["nDTW"] > 0.95
    assert summary["max_steps"] == 150  # the embedded benchmark's limit
    rows = read_progress(tmp_path / "episodes.rank0.jsonl")
    assert all(len(r["trajectory"]) == r["steps"] for r in rows)  # STOP adds no position
    # the actions taken, each episode the expert's own ending in its STOP (what diagnose's stuck count reads)
    from finevln.datasets.reader import open_dataset

    ds = open_dataset(tiny_root, "val_unseen")
    assert all(r["actions"] == [int(a) for a in ds.demonstration(r["episode_id"]).actions] for r in rows)
    assert json.loads((tmp_path / "metrics.json").read_text())["episodes"] == 3


def test_resume_skips_finished_and_ignores_torn_line(tiny_root, tmp_path):
    evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=1, progress=False)
    path = tmp_path / "episodes.rank0.jsonl"
    first = read_progress(path)
    assert len(first) == 1
    with open(path, "a") as f:
        f.write('{"episode_id": "torn')  # a crash in the middle of a write
    summary = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, progress=False)
    assert summary["episodes"] == 3
    ids = [r["episode_id"] for r in read_progress(path)]
    assert len(ids) == len(set(ids)) == 3 and ids[0] == first[0]["episode_id"]


def test_crashed_worker_is_retried_then_reported(tiny_root, tmp_path, monkeypatch):
    real = evaluator._worker_run
    marker = tmp_path / "crashed_once"
    victim = sorted(e.episode_id for e in _episodes(tiny_root))[0]

    def crashing(episode_id, settings, threshold):
        if episode_id == victim and not marker.exists():
            marker.write_text("x")
            os._exit(3)  # the whole worker process dies, as in a segfault
        return real(episode_id, settings, threshold)

    monkeypatch.setattr(evaluator, "_worker_run", crashing)
    summary = evaluate(tiny_root, "val_unseen", tmp_path / "a", AgentSpec("expert"), workers=2, progress=False)
    assert marker.exists() and summary["episodes"] == 3 and summary["episodes_failed"] == 0

    def always_crash(episode_id, settings, threshold):
        if episode_id == victim:
            os._exit(3)
        return real(episode_id, settings, threshold)

    monkeypatch.setattr(evaluator, "_worker_run", always_crash)
    summary = evaluate(tiny_root, "val_unseen", tmp_path / "b", AgentSpec("expert"), workers=1,
                       settings=EvalSettings(retries=1), progress=False)
    assert summary["episodes"] == 2 and summary["episodes_failed"] == 1
    failed = json.loads((tmp_path / "b" / "failed.rank0.jsonl").read_text())
    assert failed == [{"episode_id": victim, "error": "worker process crashed"}]


def test_shard_by_scene_covers_everything_once(tiny_root):
    eps = _episodes(tiny_root, "train")
    shards = [shard_episodes(eps, r, 2) for r in range(2)]
    ids = [e.episode_id for s in shards for e in s]
    assert sorted(ids) == sorted(e.episode_id for e in eps)
    assert not {e.scene_id for e in shards[0]} & {e.scene_id for e in shards[1]}


def test_unknown_split_and_bad_checkpoint_are_clear(tiny_root, tmp_path, capsys):
    from finevln.cli import main

    assert main(["eval", "--expert", "--data", str(tiny_root), "--split", "test"]) == 2
    err = capsys.readouterr().err
    assert "split 'test' does not exist" in err and "val_unseen" in err
    assert main(["eval", str(tmp_path / "nothing"), "--split", "val_unseen"]) == 2
    assert "nothing" in capsys.readouterr().err


def _episodes(root: Path, split: str = "val_unseen"):
    from finevln.datasets.reader import open_dataset

    return open_dataset(root, split).episodes


def test_default_step_limit_covers_the_longest_expert_episode(tmp_path):
    import json

    from finevln.eval.evaluator import EMBEDDED_MAX_STEPS, VLNCE_MAX_STEPS, default_max_steps

    assert default_max_steps(tmp_path) == VLNCE_MAX_STEPS  # no dataset.json: VLN-CE data
    (tmp_path / "dataset.json").write_text(json.dumps({"splits": {"a": {"max_steps": 60}, "b": {"max_steps": 200}}}))
    assert default_max_steps(tmp_path, "a") == EMBEDDED_MAX_STEPS
    assert default_max_steps(tmp_path, "b") == 340  # 1.7 x the longest expert episode
    assert default_max_steps(tmp_path, "missing") == EMBEDDED_MAX_STEPS


def test_resume_refuses_other_settings(tiny_root, tmp_path):
    evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=1, progress=False)
    with pytest.raises(ValueError, match="max_steps"):
        evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=2, progress=False,
                 settings=EvalSettings(max_steps=40))
    summary = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=2, progress=False)
    assert summary["episodes"] == 2  # the same settings resume


def _copy_with_other_content(root: Path, dest: Path, keep: int = 2) -> Path:
    """A copy of ``root`` whose val_unseen keeps the first ``keep`` episode ids, with other
    content (the goal moved), as issue 13's data set B."""
    import gzip
    import shutil

    shutil.copytree(root, dest)
    path = dest / "episodes" / "val_unseen.json.gz"
    data = json.loads(gzip.decompress(path.read_bytes()))
    data["episodes"] = sorted(data["episodes"], key=lambda e: (e["scene_id"], e["episode_id"]))[:keep]
    for ep in data["episodes"]:
        ep["goals"][0]["position"][0] += 0.5
    path.write_bytes(gzip.compress(json.dumps(data).encode()))
    return dest


def test_another_data_root_with_the_same_ids_is_refused_naming_the_data(tiny_root, tmp_path):
    evaluate(tiny_root, "val_unseen", tmp_path / "out", AgentSpec("expert"), workers=1, progress=False)
    other = _copy_with_other_content(tiny_root, tmp_path / "B")
    with pytest.raises(ValueError, match="data_sha256"):
        evaluate(other, "val_unseen", tmp_path / "out", AgentSpec("expert"), workers=1, progress=False)
    fresh = evaluate(other, "val_unseen", tmp_path / "fresh", AgentSpec("expert"), workers=1, progress=False)
    assert fresh["episodes"] == fresh["episodes_expected"] == 2


def test_limit_after_a_full_run_counts_only_the_selected_episodes(tiny_root, tmp_path):
    full = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, progress=False)
    assert full["episodes"] == 3
    two = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=2, progress=False)
    assert two["episodes"] == two["episodes_expected"] == 2 and two["episodes_missing"] == []
    assert json.loads((tmp_path / "metrics.json").read_text())["episodes"] == 2
    assert evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=0,
                    progress=False)["episodes"] == 3  # 0 = every episode
    with pytest.raises(ValueError, match="limit"):
        evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=-1, progress=False)


def test_missing_episodes_make_eval_exit_nonzero_naming_them(tiny_root, tmp_path, monkeypatch, capsys):
    from finevln.cli import main

    real = evaluator._worker_run
    victim = sorted(e.episode_id for e in _episodes(tiny_root))[0]

    def always_crash(episode_id, settings, threshold):
        if episode_id == victim:
            os._exit(3)
        return real(episode_id, settings, threshold)

    monkeypatch.setattr(evaluator, "_worker_run", always_crash)
    rc = main(["eval", "--expert", "--data", str(tiny_root), "--out", str(tmp_path), "--workers", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "2 of 3 episodes" in err and victim in err


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory):
    from finevln.train.config import load_experiment
    from finevln.train.loop import train

    here = tmp_path_factory.mktemp("ckpt")
    tiny = Path(__file__).resolve().parents[2] / "experiments" / "tiny_discrete.yaml"
    return train(load_experiment(tiny, [f"output_dir={here}", "train.steps=4"])).run_dir


def test_checkpoint_identity_is_its_content_not_its_path(synthetic_run, tiny_root, tmp_path, monkeypatch):
    from finevln.eval.evaluator import check_resume_settings, evaluation_identity
    from finevln.train.checkpoint import resolve_checkpoint

    settings = EvalSettings(max_steps=10)
    ckpt = resolve_checkpoint(synthetic_run)
    monkeypatch.chdir(ckpt.parent)
    ways = [str(synthetic_run), str(ckpt), ckpt.name, os.path.relpath(synthetic_run)]
    ids = [evaluation_identity(tiny_root, "val_unseen", AgentSpec("checkpoint", w), settings, 1.5) for w in ways]
    assert all(i == ids[0] for i in ids)
    check_resume_settings(tmp_path, 0, ids[0])
    check_resume_settings(tmp_path, 0, ids[-1])  # the demo's run dir vs the CLI's checkpoint dir: same evaluation


def test_checkpoint_not_fitting_its_config_is_one_error_before_any_worker(synthetic_run, tiny_root, tmp_path, capsys):
    import shutil

    from finevln.cli import main
    from finevln.train.checkpoint import resolve_checkpoint

    bad = tmp_path / "bad"
    shutil.copytree(resolve_checkpoint(synthetic_run), bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["backbone"]["vlm"]["num_layers"] += 1
    (bad / "config.json").write_text(json.dumps(cfg))
    out = tmp_path / "out"
    rc = main(["eval", str(bad), "--data", str(tiny_root), "--out", str(out), "--no-progress"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1 and "does not fit" in err[0] and "missing" in err[0] and "unexpected" in err[0]
    assert not list(out.glob("episodes.rank*.jsonl")) and not (out / "metrics.json").exists()


def _without_dataset_json(root: Path, dest: Path) -> Path:
    """``root`` as a data root without its ``dataset.json`` (links to everything else)."""
    dest.mkdir()
    for child in root.iterdir():
        if child.name != "dataset.json":
            (dest / child.name).symlink_to(child)
    return dest


def test_a_data_root_without_dataset_json_is_refused_unless_the_command_gives_both_settings(tiny_root, tmp_path, capsys):
    from finevln.cli import main
    from finevln.core.errors import FinevlnError

    bare = _without_dataset_json(tiny_root, tmp_path / "bare")
    for settings in (EvalSettings(), EvalSettings(max_steps=150), EvalSettings(success_distance=1.5)):
        with pytest.raises(FinevlnError, match="dataset.json: missing.*--success-distance and --max-steps"):
            evaluate(bare, "val_unseen", tmp_path / "out", AgentSpec("expert"), workers=1, settings=settings,
                     progress=False)
    assert main(["eval", "--expert", "--data", str(bare), "--out", str(tmp_path / "cli"), "--no-progress"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and str(bare / "dataset.json") in err[0]
    summary = evaluate(bare, "val_unseen", tmp_path / "given", AgentSpec("expert"), workers=1, progress=False,
                       settings=EvalSettings(max_steps=120, success_distance=1.25))
    assert summary["episodes"] == 3 and summary["settings_from"] == "command"
    recorded = json.loads((tmp_path / "given" / "settings.rank0.json").read_text())
    assert (recorded["max_steps"], recorded["success_distance"]) == (120, 1.25)
    assert json.loads((tmp_path / "given" / "metrics.json").read_text())["success_distance"] == 1.25


def test_the_settings_come_from_dataset_json_and_say_so(tiny_root, tmp_path):
    summary = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=1, progress=False)
    meta = json.loads((tiny_root / "dataset.json").read_text())
    assert summary["success_distance"] == meta["success_distance"] and summary["settings_from"] == "dataset.json"


def test_an_identity_without_results_is_replaced(tmp_path):
    from finevln.eval.evaluator import check_resume_settings

    check_resume_settings(tmp_path, 0, {"split": "val_unseen", "max_steps": 10})
    check_resume_settings(tmp_path, 0, {"split": "val_unseen", "max_steps": 20})  # nothing evaluated under the first
    assert json.loads((tmp_path / "settings.rank0.json").read_text())["max_steps"] == 20
    (tmp_path / "episodes.rank0.jsonl").write_text(json.dumps({"episode_id": "a"}) + "\n")
    with pytest.raises(ValueError, match="another identity"):
        check_resume_settings(tmp_path, 0, {"split": "val_unseen", "max_steps": 30})


def test_a_refused_checkpoint_leaves_no_identity_and_the_fixed_one_evaluates(synthetic_run, tiny_root, tmp_path,
                                                                           monkeypatch, capsys):
    import shutil

    from finevln.cli import main
    from finevln.train.checkpoint import resolve_checkpoint

    ckpt = tmp_path / "ckpt"
    shutil.copytree(resolve_checkpoint(synthetic_run), ckpt)
    good = (ckpt / "config.json").read_text()
    cfg = json.loads(good)
    cfg["backbone"]["vlm"]["num_layers"] += 1
    (ckpt / "config.json").write_text(json.dumps(cfg))
    out = tmp_path / "out"
    argv = ["eval", str(ckpt), "--data", str(tiny_root), "--out", str(out), "--workers", "1", "--limit", "1",
            "--no-progress"]
    assert main(argv) == 2 and "does not fit" in capsys.readouterr().err
    assert not (out / "settings.rank0.json").exists()
    (ckpt / "config.json").write_text(good)  # the fix
    # the synthetic run has no vision tower for these houses: the expert plays its part, so the
    # evaluation itself (identity, rollouts, records) is the real one
    monkeypatch.setattr(AgentSpec, "build", lambda self, root, split: evaluator.ExpertAgent(root, split))
    assert main(argv) == 0, capsys.readouterr().err
    assert len(read_progress(out / "episodes.rank0.jsonl")) == 1


def test_an_agent_that_cannot_be_built_stops_the_evaluation_once_with_its_error(synthetic_run, tiny_root, tmp_path,
                                                                               capsys):
    from finevln.cli import main

    # the synthetic run was not trained on these houses' vision tower (or names one that is not
    # here, depending on what the session's tiny root holds): every worker fails to build its
    # agent the same way
    out = tmp_path / "out"
    rc = main(["eval", str(synthetic_run), "--data", str(tiny_root), "--out", str(out), "--workers", "2",
               "--no-progress"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1, err
    assert "tower" in err[0] and "while a worker built its agent" in err[0] and "crashed" not in err[0]
    assert not (out / "failed.rank0.jsonl").exists() and not list(out.glob("episodes.rank*.jsonl"))
