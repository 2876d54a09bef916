"""The NavEnv contract, run for every entry of ``finevln.envs.ENVS`` whose simulator is
importable here (habitat-sim is not installable on CPU CI: its case is skipped with a reason):
reset, step, move, snapshot / restore bit-identical, geodesic distance, boxes where the env has
them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from finevln.core.actions import Action, Observation
from finevln.envs import ENVS, NavEnv

from contract_cases import ENV_CASES

pytestmark = pytest.mark.sim
NAMES = sorted(ENVS)


def test_every_env_has_a_contract_case():
    assert set(ENVS) <= set(ENV_CASES), (
        f"add a case for {sorted(set(ENVS) - set(ENV_CASES))} to tests/contracts/conftest.py")


@pytest.fixture(params=NAMES)
def case(request, tmp_path):
    importable, make = ENV_CASES[request.param]
    if not importable():
        pytest.skip(f"the {request.param} simulator is not importable here")
    env, episode = make(tmp_path)
    yield env, episode
    env.close()


def _frame(obs: Observation):
    return [np.asarray(obs.rgb).copy(), np.asarray(obs.depth).copy(), np.asarray(obs.position).copy(), float(obs.yaw)]


def test_navenv_contract(case):
    env, episode = case
    assert isinstance(env, NavEnv)
    obs = env.reset(episode)
    h, w = obs.rgb.shape[:2]
    assert obs.rgb.dtype == np.uint8 and obs.rgb.shape == (h, w, 3)
    assert obs.depth.shape == (h, w) and np.isfinite(obs.depth).all() and (obs.depth >= 0).all()
    assert obs.pose.shape == (4, 4) and obs.intrinsics.shape == (3, 3)
    assert np.allclose(obs.position[[0, 2]], np.asarray(episode.start_position)[[0, 2]], atol=1e-6)
    if obs.boxes is not None:  # simulator-only fields: where the env has them, they are consistent
        assert obs.boxes.shape == (len(obs.entity_ids), 4) and obs.visible.shape == (len(obs.entity_ids),)
    d0 = env.geodesic_distance()
    assert math.isfinite(d0) and d0 >= float(np.linalg.norm((obs.position - np.asarray(episode.goal_position))[[0, 2]])) - 1e-6
    assert not env.done

    env.step(int(Action.TURN_LEFT))
    state = env.snapshot()
    plan = [int(Action.MOVE_FORWARD), int(Action.TURN_RIGHT), int(Action.MOVE_FORWARD), int(Action.MOVE_FORWARD)]
    first = [_frame(env.step(a)) for a in plan]
    moved = env.move(0.6, math.radians(20))  # continuous motion, longer than one FORWARD step
    first.append(_frame(moved))
    assert math.isfinite(env.geodesic_distance())
    env.restore(state)
    env.step(int(Action.TURN_LEFT))  # another branch
    env.restore(state)
    second = [_frame(env.step(a)) for a in plan] + [_frame(env.move(0.6, math.radians(20)))]
    for a, b in zip(first, second):
        for x, y in zip(a, b):
            assert np.array_equal(np.asarray(x), np.asarray(y)), "restore must replay bit-identically"

    env.step(int(Action.STOP))
    assert env.done
