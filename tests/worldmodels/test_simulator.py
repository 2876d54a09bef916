"""The simulator as world model reaches o_t either way: replaying the demonstrated actions, or
putting the agent at the recorded pose (what a DAgger rollout's continuous moves need) gives the
same counterfactual frames bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.sim


def test_a_recorded_pose_gives_the_replayed_rollout(tiny_pipeline):
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env
    from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions
    from finevln.worldmodels.base import RolloutContext
    from finevln.worldmodels.simulator import SimulatorWorldModel

    dataset = open_dataset(tiny_pipeline, "train")
    demo = dataset.demonstration(dataset.episodes[0].episode_id)
    env = make_env(tiny_pipeline, width=demo.rgb.shape[2], height=demo.rgb.shape[1])
    try:
        model = SimulatorWorldModel(env)
        for t in (0, demo.num_frames // 2, demo.num_frames - 3):
            actions, keep = counterfactual_actions(demo.actions, t, CounterfactualConfig())
            replayed = model.rollout(RolloutContext(demo.episode, t, demo.actions[:t]), actions, keep)
            placed = model.rollout(RolloutContext(demo.episode, t, demo.actions[:t],
                                                  pose=(demo.positions[t], float(demo.yaws[t]))), actions, keep)
            assert len(replayed.rgb) and np.array_equal(replayed.steps, placed.steps)
            for name in ("rgb", "boxes", "visible"):
                assert np.array_equal(getattr(replayed, name), getattr(placed, name)), f"t={t}: {name} differ"
    finally:
        env.close()


def test_the_unrendered_prefix_gives_the_frames_of_a_fully_rendered_replay(tiny_pipeline):
    """The world model moves to a counterfactual's first kept frame without rendering
    (``EpisodeSteps.unobserved``); the frames it returns equal a replay that renders every step."""
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env
    from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions
    from finevln.worldmodels.base import RolloutContext
    from finevln.worldmodels.simulator import SimulatorWorldModel

    dataset = open_dataset(tiny_pipeline, "train")
    demo = dataset.demonstration(dataset.episodes[0].episode_id)
    env = make_env(tiny_pipeline, width=demo.rgb.shape[2], height=demo.rgb.shape[1])
    try:
        model = SimulatorWorldModel(env)
        with env.unobserved():
            assert env.reset(demo.episode) is None and env.step(int(demo.actions[0])) is None
        assert env.step(int(demo.actions[1])) is not None  # rendering is back on leaving
        for t in (1, demo.num_frames // 2):
            actions, keep = counterfactual_actions(demo.actions, t, CounterfactualConfig())
            for pose in (None, (demo.positions[t], float(demo.yaws[t]))):
                got = model.rollout(RolloutContext(demo.episode, t, demo.actions[:t], pose=pose), actions, keep)
                env.reset(demo.episode)  # the reference: every step rendered
                for a in [*demo.actions[:t], *actions[:keep]]:
                    env.step(int(a))
                frames = [env.step(int(a)) for a in actions[keep:]]
                assert len(frames) == len(got.rgb) > 0
                assert np.array_equal(got.rgb, np.stack([o.rgb for o in frames])), f"t={t}, pose={pose is not None}"
                assert np.array_equal(got.boxes, np.stack([o.boxes for o in frames]))
    finally:
        env.close()
