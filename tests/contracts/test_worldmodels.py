"""The WorldModel contract, run for every entry of ``finevln.worldmodels.WORLD_MODELS``: a
rollout returns the frames after ``actions[keep_from:]`` with their absolute indices, at the
demonstration's resolution, deterministic for the same inputs, with a stable identity for the
store's manifest; the simulator also replays the demonstration bit-identically. Each entry is
built by ``build_world_model(name, env, **options)`` with its options from
``WORLD_MODEL_CASES`` (the learned model: a checkpoint fitted in seconds to the case's env)."""

from __future__ import annotations

import numpy as np
import pytest

from finevln.core.actions import Action
from finevln.worldmodels import WORLD_MODELS, RolloutContext, WorldModel, build_world_model

from contract_cases import ENV_CASES, WORLD_MODEL_CASES

pytestmark = pytest.mark.sim
NAMES = sorted(WORLD_MODELS)


def test_every_world_model_is_in_the_contract():
    assert NAMES, "the world-model table is empty"
    assert sorted(WORLD_MODEL_CASES) == NAMES, "every WORLD_MODELS entry needs its case in contract_cases.py"


@pytest.mark.parametrize("name", NAMES)
def test_world_model_contract(name, tmp_path):
    env, episode = ENV_CASES["miniworld"][1](tmp_path)
    try:
        demo = [env.reset(episode).rgb.copy()]
        actions = [int(Action.TURN_LEFT), int(Action.MOVE_FORWARD), int(Action.MOVE_FORWARD), int(Action.TURN_RIGHT),
                   int(Action.MOVE_FORWARD)]
        demo += [env.step(a).rgb.copy() for a in actions]
        wm = build_world_model(name, env, **WORLD_MODEL_CASES[name](env, episode, tmp_path))
        assert isinstance(wm, WorldModel) and isinstance(wm.identity, str) and wm.identity
        t = 1
        ctx = RolloutContext(episode, t, np.asarray(actions[:t]), context_frames=np.stack(demo[: t + 1]))
        seq = np.asarray(actions[t:])
        roll = wm.rollout(ctx, seq, keep_from=2)
        assert roll.steps.tolist() == [t + 3, t + 4, t + 5][: len(seq) - 2]
        assert roll.rgb.dtype == np.uint8 and roll.rgb.shape[1:] == demo[0].shape and np.isfinite(roll.rgb).all()
        again = wm.rollout(ctx, seq, keep_from=2)
        assert np.array_equal(again.rgb, roll.rgb), "a rollout must be deterministic"
        if name == "simulator":  # the simulator replays the demonstration exactly
            full = wm.rollout(ctx, seq, keep_from=0)
            assert np.array_equal(full.rgb, np.stack(demo[t + 1:]))
        flipped = seq.copy()
        flipped[-1] = int(Action.TURN_LEFT)
        branch = wm.rollout(ctx, flipped, keep_from=len(seq) - 1)
        assert branch.steps.tolist() == [t + len(seq)]
        assert not np.array_equal(branch.rgb[0], demo[-1]), "a flipped action must change the frame"
    finally:
        env.close()
