"""A DAgger round's rollouts on the tiny preset: every visited frame carries the expert's label
there (recomputed by replaying the executed actions with a fresh env and expert), beta = 1 gives
the demonstrations themselves, an interrupted round resumes to the same bytes, and the continuous
head's waypoint labels are the expert's own path from each visited state, prepared into the store."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from dagger_helpers import Replay, files_of, learner_of

pytestmark = pytest.mark.sim


def _collect(root, data_root, ids, settings, learner=None, **kw):
    from finevln.train.dagger.data import collect_round

    identity = {"round": 1, "settings": repr(settings), "episodes": ids}
    return collect_round(Path(root), Path(data_root), "train", ids, settings, identity, train_seed=0, round_index=1,
                         max_steps_factor=2.0, learner=learner, progress=False, **kw)


def _ids(data_root):
    from finevln.datasets.reader import open_dataset

    return [e.episode_id for e in open_dataset(data_root, "train").episodes]


@pytest.fixture(scope="module")
def learner_round(tiny_pipeline, round0, tmp_path_factory):
    """Round 1 at beta = 0.5 with the round-0 policy as the learner, collected in one go."""
    from finevln.train.dagger.rollout import RolloutSettings

    root = tmp_path_factory.mktemp("round1") / "rollouts"
    summary = _collect(root, tiny_pipeline, _ids(tiny_pipeline), RolloutSettings(0.5), lambda: learner_of(round0))
    return root, summary


def test_every_label_is_the_experts_action_at_the_visited_state(tiny_pipeline, learner_round):
    from finevln.core.actions import Action
    from finevln.datasets.reader import open_dataset

    root, summary = learner_round
    rollouts = open_dataset(root, "train")
    assert summary["episodes"] == len(rollouts.episodes) == len(_ids(tiny_pipeline))
    assert summary["by_expert"] < summary["frames"] and summary["disagreements"] > 0  # the learner did act
    replay = Replay(tiny_pipeline)
    try:
        for episode in rollouts.episodes:
            demo = rollouts.demonstration(episode.episode_id)
            expert, route, state = replay.start(episode.episode_id)
            for t in range(demo.num_frames):
                replay.check_pose(demo, t)
                decision = expert.decide(route, state)
                assert decision.action == demo.actions[t], f"{episode.episode_id} frame {t}: label is not the expert's"
                if t == demo.num_frames - 1:
                    break
                executed = int(demo.executed_actions[t])
                assert executed != Action.STOP  # only the last frame's action may stop the episode
                expert.observe(route, state, decision, executed, replay.env.step(executed))
    finally:
        replay.close()


def test_a_learner_stop_away_from_the_goal_is_not_taken(learner_round):
    from finevln.core.actions import Action
    from finevln.datasets import lerobot as lr

    root, summary = learner_round
    seen = 0
    for parquet in sorted(root.rglob("*.parquet")):
        table = lr.read_parquet(parquet)
        ignored = table["learner_stop_ignored"].astype(bool)
        assert (table["learner_action"][ignored] == Action.STOP).all()
        assert (table["executed_action"][ignored] == table["action"][ignored]).all()  # the expert's action instead
        assert (table["distance_to_goal"][ignored] > 1.5).all()
        seen += int(ignored.sum())
    assert seen == summary["learner_stops_ignored"]


def test_beta_one_rolls_out_the_demonstrations(tiny_pipeline, tmp_path):
    from finevln.datasets import lerobot as lr
    from finevln.train.dagger.rollout import RolloutSettings

    ids = _ids(tiny_pipeline)
    _collect(tmp_path / "rollouts", tiny_pipeline, ids, RolloutSettings(1.0))  # no learner is ever built
    demo_dir, rollout_dir = tiny_pipeline / "trajectories" / "train", tmp_path / "rollouts" / "trajectories" / "train"
    parquets = sorted(p.relative_to(demo_dir) for p in demo_dir.rglob("*.parquet"))
    assert parquets == sorted(p.relative_to(rollout_dir) for p in rollout_dir.rglob("*.parquet"))
    for rel in parquets:
        demo, roll = lr.read_parquet(demo_dir / rel), lr.read_parquet(rollout_dir / rel)
        for column in demo:
            assert np.array_equal(demo[column], roll[column]), f"{rel}: column {column} differs from the demonstration"
        assert np.array_equal(roll["executed_action"], demo["action"]) and roll["by_expert"].all()
    def frames(folder):
        return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file() and "videos" in p.parts}

    assert frames(demo_dir) == frames(rollout_dir)


def test_an_interrupted_round_resumes_to_the_same_bytes(tiny_pipeline, round0, learner_round, tmp_path, monkeypatch):
    from finevln.datasets import lerobot as lr
    from finevln.train.dagger import data
    from finevln.train.dagger.rollout import RolloutSettings

    reference, _ = learner_round
    real, calls = data.write_episode, []

    def killed(root, split, record, frames, generation):
        calls.append(record["episode_id"])
        if len(calls) == 2:  # the second episode dies after some of its frames
            scene = root / "trajectories" / split / record["scene_id"]
            lr.write_frames(scene, int(record["episode_index"]), [f.obs.rgb for f in frames[:3]], None,
                            rgb_format=record["rgb_format"])
            raise KeyboardInterrupt
        real(root, split, record, frames, generation)

    monkeypatch.setattr(data, "write_episode", killed)
    ids = _ids(tiny_pipeline)
    with pytest.raises(KeyboardInterrupt):
        _collect(tmp_path / "rollouts", tiny_pipeline, ids, RolloutSettings(0.5), lambda: learner_of(round0))
    assert not (tmp_path / "rollouts" / data.SUMMARY).exists()
    monkeypatch.setattr(data, "write_episode", real)
    _collect(tmp_path / "rollouts", tiny_pipeline, ids, RolloutSettings(0.5), lambda: learner_of(round0))
    assert files_of(tmp_path / "rollouts") == files_of(reference)


class RandomMover:
    """A stand-in learner of the continuous head: seeded random moves, and now and then a stop."""

    def __init__(self) -> None:
        self.policy = self.backbone = self

    def reset(self, episode) -> None: ...

    def set_scene_entities(self, names) -> None: ...

    def observe_batch(self, obs):
        return None

    def sample(self, batch, generator):
        u = torch.rand(3, generator=generator)
        return 0.3 * float(u[0]), 0.8 * (float(u[1]) - 0.5), bool(u[2] < 0.05)

    def to_command(self, decision):
        return decision


def test_continuous_labels_are_the_experts_waypoints_and_reach_the_store(tiny_pipeline, tmp_path):
    from finevln.core.motion import relative_waypoints
    from finevln.datasets import lerobot as lr
    from finevln.datasets.reader import open_dataset
    from finevln.datasets.vlnce import read_split
    from finevln.prepare.pipeline import PrepareConfig, build_components, prepare_split
    from finevln.core.config import from_dict
    from finevln.core.io import read_json
    from finevln.train.dagger.rollout import RolloutSettings
    from finevln.train.sources.store import PreparedDataset

    chunk = 4
    settings = RolloutSettings(0.3, lookahead=10, waypoints=chunk)
    ids = _ids(tiny_pipeline)[:2]
    _collect(tmp_path / "rollouts", tiny_pipeline, ids, settings, RandomMover)
    rollouts = open_dataset(tmp_path / "rollouts", "train")
    records = {r["episode_id"]: r for r in read_split(tmp_path / "rollouts", "train")[0]}
    replay = Replay(tiny_pipeline)
    moves = 0
    try:
        for episode in rollouts.episodes:
            demo = rollouts.demonstration(episode.episode_id)
            table = lr.read_parquet(lr.parquet_path(tmp_path / "rollouts" / "trajectories" / "train" / episode.scene_id,
                                                    records[episode.episode_id]["episode_index"]))
            expert, route, state = replay.start(episode.episode_id)
            for t in range(demo.num_frames):
                replay.check_pose(demo, t)
                decision = expert.decide(route, state)
                assert decision.action == demo.actions[t] == demo.label_chunks[t, 0]
                # the expert alone from here: a fork of the replayed state drives a snapshot
                snapshot, fork, d, path = replay.env.snapshot(), copy.deepcopy(state), decision, [replay.env.position]
                yaws = [replay.env.yaw]
                while d is not None and d.action != 0 and len(path) <= chunk:
                    o = replay.env.step(d.action)
                    path.append(replay.env.position)
                    yaws.append(replay.env.yaw)
                    expert.observe(route, fork, d, d.action, o)
                    d = expert.decide(route, fork)
                replay.env.restore(snapshot)
                want, mask = relative_waypoints(np.asarray(path), np.asarray(yaws), 0, chunk)
                assert np.allclose(demo.label_trajectory[t], want, atol=1e-6) and (demo.label_trajectory_mask[t] == mask).all()
                if t == demo.num_frames - 1:
                    break
                executed = int(demo.executed_actions[t])
                obs = replay.env.move(*table["executed_motion"][t]) if executed < 0 else replay.env.step(executed)
                moves += executed < 0
                expert.observe(route, state, decision, executed, obs)
    finally:
        replay.close()
    assert moves > 0  # the learner's continuous moves were replayed

    store = tmp_path / "prepared"
    raw = read_json(tiny_pipeline / "prepared" / "train" / "store_config.json")["config"]
    config = from_dict(PrepareConfig, raw, "prepare")
    report = prepare_split(rollouts, store, "train", config, build_components(config, tiny_pipeline),
                           data_root=tmp_path / "rollouts", progress=False)
    assert report.manifest is not None and report.manifest["counts"]["counterfactual"]["rollouts"] > 0
    prepared = PreparedDataset(store, "train", num_slots=2, history=2, chunk=chunk, with_fine=True)
    demo = rollouts.demonstration(prepared.episode_ids[0])
    for i in range(demo.num_frames):
        sample = prepared[i]
        assert torch.equal(sample["trajectory"], torch.from_numpy(demo.label_trajectory[i]))
        assert sample["action"] == demo.actions[i] and sample["stop"] == float(demo.actions[i] == 0)
