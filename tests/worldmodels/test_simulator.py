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
