"""The NavEnv contract, one function every ``ENVS`` entry must pass (tests/envs/test_navenv_contract.py
runs it for each entry whose simulator is importable)."""

from __future__ import annotations

import math

import numpy as np

from finevln.core.actions import Action, Observation
from finevln.envs.base import NavEnv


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
    e = len(obs.entity_ids)
    assert obs.boxes.shape == (e, 4) and obs.visible.shape == (e,)
    assert (obs.boxes[~obs.visible] == 0).all()
    assert obs.step == step


def _angle(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def check_nav_env(env: NavEnv, episode, turn_deg: float, **reset_kwargs) -> None:
    """Reset, discrete and continuous motion, geodesic distance, snapshot/restore, STOP, done."""
    assert isinstance(env, NavEnv)
    obs = env.reset(episode, **reset_kwargs)
    _check_obs(obs, 0)
    np.testing.assert_allclose(obs.position[[0, 2]], np.asarray(episode.start_position)[[0, 2]], atol=1e-3)
    assert abs(_angle(obs.yaw - episode.start_yaw)) < 1e-3
    d0 = env.geodesic_distance()
    assert math.isfinite(d0) and d0 >= 0
    left = env.step(int(Action.TURN_LEFT))
    _check_obs(left, 1)
    assert abs(_angle(left.yaw - obs.yaw - math.radians(turn_deg))) < 1e-3
    state = env.snapshot()
    after = [env.step(int(Action.MOVE_FORWARD)), env.move(0.1, -0.2)]
    assert abs(_angle(after[1].yaw - after[0].yaw + 0.2)) < 1e-3
    back = env.restore(state)
    np.testing.assert_allclose(back.position, left.position, atol=1e-5)
    assert abs(_angle(back.yaw - left.yaw)) < 1e-5 and back.step == 1
    np.testing.assert_array_equal(back.rgb, left.rgb)
    again = env.step(int(Action.MOVE_FORWARD))
    np.testing.assert_allclose(again.position, after[0].position, atol=1e-5)
    np.testing.assert_array_equal(again.rgb, after[0].rgb)
    assert not env.done
    env.step(int(Action.STOP))
    assert env.done
    try:
        env.step(int(Action.MOVE_FORWARD))
    except RuntimeError:
        pass
    else:
        raise AssertionError("a step after STOP must raise")
