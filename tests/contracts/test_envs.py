"""The NavEnv contract, run for every entry of ``finevln.envs.ENVS`` whose simulator can run
here (Habitat needs habitat-sim and scenes: its case is skipped with the reason): observations
(OpenCV camera axes along the heading), reset at the episode start, turns of the env's step,
discrete and continuous motion (a move longer than one FORWARD step included), geodesic
distance, snapshot / restore bit-identical, STOP ends the episode and a step after it raises,
boxes where the env has them."""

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
    why_not, make = ENV_CASES[request.param]
    reason = why_not()
    if reason:
        pytest.skip(reason)
    env, episode = make(tmp_path)
    yield env, episode
    env.close()


def _angle(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def _check_obs(obs: Observation, step: int) -> None:
    assert isinstance(obs, Observation)
    h, w = obs.rgb.shape[:2]
    assert obs.rgb.dtype == np.uint8 and obs.rgb.shape == (h, w, 3)
    assert obs.depth.dtype == np.float32 and obs.depth.shape == (h, w)
    assert np.isfinite(obs.depth).all() and (obs.depth >= 0).all()
    assert obs.pose.shape == (4, 4) and obs.intrinsics.shape == (3, 3)
    r = obs.pose[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
    # OpenCV camera axes: z forward is the agent's heading, y points down
    np.testing.assert_allclose(r[:, 2], [math.cos(obs.yaw), 0.0, -math.sin(obs.yaw)], atol=1e-4)
    assert r[1, 1] < -0.99
    if obs.has_instance_boxes:  # simulator-only fields: where the env has them, they are consistent
        e = len(obs.entity_ids)
        assert obs.boxes.shape == (e, 4) and obs.visible.shape == (e,)
        assert (obs.boxes[~obs.visible] == 0).all()
    assert obs.step == step


def _frame(obs: Observation):
    return [np.asarray(obs.rgb).copy(), np.asarray(obs.depth).copy(), np.asarray(obs.position).copy(), float(obs.yaw)]


def test_navenv_contract(case):
    env, episode = case
    assert isinstance(env, NavEnv)
    obs = env.reset(episode)
    _check_obs(obs, 0)
    np.testing.assert_allclose(obs.position[[0, 2]], np.asarray(episode.start_position)[[0, 2]], atol=1e-3)
    assert abs(_angle(obs.yaw - episode.start_yaw)) < 1e-3
    d0 = env.geodesic_distance()
    assert math.isfinite(d0) and d0 >= float(np.linalg.norm((obs.position - np.asarray(episode.goal_position))[[0, 2]])) - 1e-6
    assert not env.done

    left = env.step(int(Action.TURN_LEFT))
    _check_obs(left, 1)
    turn_deg = getattr(getattr(env, "config", None), "turn_step_deg", 15.0)
    assert abs(_angle(left.yaw - obs.yaw - math.radians(turn_deg))) < 1e-3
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
    with pytest.raises(RuntimeError):  # a step after STOP is an error, not a silent no-op
        env.step(int(Action.MOVE_FORWARD))
