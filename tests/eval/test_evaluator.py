"""The evaluator: expert replay scores SR = 1, resumption skips finished episodes, a crashed
worker's episodes are retried and never silently dropped, ranks shard by scene."""

import json
import os
from pathlib import Path

import pytest

from finevln.eval import evaluator
from finevln.eval.evaluator import AgentSpec, EvalSettings, evaluate, read_jsonl, shard_episodes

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
    rows = read_jsonl(tmp_path / "episodes.rank0.jsonl")
    assert all(len(r["trajectory"]) == r["steps"] for r in rows)  # STOP adds no position
    assert json.loads((tmp_path / "metrics.json").read_text())["episodes"] == 3


def test_resume_skips_finished_and_ignores_torn_line(tiny_root, tmp_path):
    evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, limit=1, progress=False)
    path = tmp_path / "episodes.rank0.jsonl"
    first = read_jsonl(path)
    assert len(first) == 1
    with open(path, "a") as f:
        f.write('{"episode_id": "torn')  # a crash in the middle of a write
    summary = evaluate(tiny_root, "val_unseen", tmp_path, AgentSpec("expert"), workers=1, progress=False)
    assert summary["episodes"] == 3
    ids = [r["episode_id"] for r in read_jsonl(path)]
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
