"""The MiniWorld NavEnv: observations, occlusion-tested boxes, motion, snapshot/restore."""

from __future__ import annotations

import math

import numpy as np
import pytest

from finevln.core.episodes import Episode
from finevln.envs.base import NavEnv
from finevln.core.actions import Action
from finevln.envs.miniworld.grid import OccupancyGrid
from finevln.datasets.scenes import DoorwaySpec, EntitySpec, RoomSpec, SceneSpec

pytestmark = pytest.mark.sim


def _episode(spec, start, yaw, goal):
    return Episode(
        episode_id="e0", trajectory_id="e0", scene_id=spec.scene_id, split="test", instruction="",
        start_position=(start[0], 0.0, start[1]), start_yaw=yaw, goal_position=(goal[0], 0.0, goal[1]),
        goal_radius=1.5, reference_path=((start[0], 0.0, start[1]), (goal[0], 0.0, goal[1])), geodesic_distance=0.0,
    )


def _two_rooms():
    """Two rooms side by side in x, doorway at z in [1.5, 2.7]; a red box in each room."""
    rooms = (RoomSpec(0, 0.0, 4.0, 0.0, 4.0), RoomSpec(1, 4.0, 8.0, 0.0, 4.0, wall_tex="brick_wall"))
    doors = (DoorwaySpec(0, 1, "z", 1.5, 2.7, 4.0),)
    ents = (
        EntitySpec(3, "red box", "box", "red", (2.0, 0.0, 0.8), (0.6, 0.6, 0.6), 0.0, 0.4243),
        EntitySpec(5, "blue box", "box", "blue", (6.0, 0.0, 0.8), (0.6, 0.6, 0.6), 0.0, 0.4243),
    )
    return SceneSpec("two_rooms", rooms, doors, ents)


def test_protocol_and_observation(sim_env):
    spec = _two_rooms()
    env = sim_env
    assert isinstance(env, NavEnv)
    obs = env.reset(_episode(spec, (2.0, 3.0), math.pi / 2, (6.0, 3.0)), scene=spec)
    assert obs.rgb.shape == (64, 64, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth.shape == (64, 64) and obs.depth.dtype == np.float32
    assert obs.pose.shape == (4, 4) and obs.intrinsics.shape == (3, 3)
    assert obs.entity_ids.tolist() == [3, 5]
    np.testing.assert_allclose(obs.pose[:3, 3], [2.0, 1.5, 3.0])
    np.testing.assert_allclose(obs.pose[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)  # facing -z (yaw 90 deg)
    assert obs.step == 0
    # the red box is straight ahead (2.2 m), the blue one is behind the wall
    assert obs.visible.tolist() == [True, False]
    x0, y0, x1, y1 = obs.boxes[0]
    assert x0 < 32 < x1 and y1 > 32  # centred horizontally, below the horizon (box is 0.6 m tall)
    assert (obs.boxes[1] == 0).all()
    # metric depth: the centre column at the box is ~2.2 - 0.3 m away
    assert abs(float(obs.depth[int(y1) - 2, 32]) - 1.9) < 0.1
    # z-depth (not ray length): the far wall at z = 0 is 3 m ahead on every row that hits it;
    # row 5 looks up 25.6 deg and hits the ceiling (y = 2.74) first, at z = 1.24 / tan(25.6 deg)
    assert abs(float(obs.depth[20, 32]) - 3.0) < 0.05
    up = math.atan((32 - 5.5) / obs.intrinsics[1, 1])
    assert abs(float(obs.depth[5, 32]) - (2.74 - 1.5) / math.tan(up)) < 0.08


def test_boxes_agree_with_projection(sim_env):
    spec = _two_rooms()
    obs = sim_env.reset(_episode(spec, (3.0, 3.2), math.radians(110), (6.0, 3.0)), scene=spec)
    e = spec.entity(3)
    world = np.array([e.position[0], e.size[1] / 2, e.position[2], 1.0])
    cam = np.linalg.inv(obs.pose) @ world
    uv = obs.intrinsics @ (cam[:3] / cam[2])
    assert obs.visible[0]
    x0, y0, x1, y1 = obs.boxes[0]
    assert x0 <= uv[0] <= x1 and y0 <= uv[1] <= y1


def test_occlusion_through_doorway(sim_env):
    spec = _two_rooms()
    # standing in room 0 looking at the blue box through the doorway vs. through the wall
    sim_env.reset(_episode(spec, (2.0, 2.1), 0.0, (6.0, 3.0)), scene=spec)
    sim_env.set_pose(np.array([3.2, 0.0, 2.1]), -math.atan2(0.8 - 2.1, 6.0 - 3.2))
    obs = sim_env.observe()
    assert obs.visible[1], "blue box seen through the doorway"
    sim_env.set_pose(np.array([3.2, 0.0, 0.5]), -math.atan2(0.8 - 0.5, 6.0 - 3.2))
    obs = sim_env.observe()
    assert not obs.visible[1], "blue box is behind the wall from here"
    # ... although it projects into the image: occlusion, not the frustum, hides it
    e = spec.entity(5)
    cam = np.linalg.inv(obs.pose) @ np.array([e.position[0], 0.3, e.position[2], 1.0])
    u, v, _ = obs.intrinsics @ (cam[:3] / cam[2])
    assert cam[2] > 0 and 0 <= u < 64 and 0 <= v < 64


def test_discrete_actions_and_collision(sim_env):
    spec = _two_rooms()
    env = sim_env
    env.reset(_episode(spec, (1.0, 3.0), 0.0, (6.0, 3.0)), scene=spec)
    obs = env.step(Action.MOVE_FORWARD)
    np.testing.assert_allclose(obs.position, [1.25, 0.0, 3.0], atol=1e-12)
    obs = env.step(Action.TURN_LEFT)
    assert abs(obs.yaw - math.radians(15)) < 1e-12
    obs = env.step(Action.TURN_RIGHT)
    obs = env.step(Action.TURN_RIGHT)
    assert abs(obs.yaw + math.radians(15)) < 1e-12
    assert obs.step == 4
    # walk into the west wall (x = 0): the agent stops touching it, radius 0.4
    env.set_pose(np.array([1.0, 0.0, 3.0]), math.pi)
    for _ in range(6):
        obs = env.step(Action.MOVE_FORWARD)
    assert 0.39 < obs.position[0] < 0.42
    x = obs.position[0]
    obs = env.move(0.5, math.pi / 2)  # continuous: a left turn from facing -x faces +z, then 0.5 m
    np.testing.assert_allclose(obs.position[[0, 2]], [x, 3.5], atol=1e-9)
    env.step(Action.STOP)
    assert env.done and env.stopped
    with pytest.raises(RuntimeError, match="e0"):
        env.step(Action.MOVE_FORWARD)


def test_step_limit(sim_env):
    from finevln.envs import make_env  # noqa: F401  (the fixture env has max_steps 500)

    spec = _two_rooms()
    env = sim_env
    env.reset(_episode(spec, (1.0, 3.0), 0.0, (6.0, 3.0)), scene=spec)
    for _ in range(env.config.max_steps):
        env.step(Action.TURN_LEFT)
    assert env.done and not env.stopped


def test_geodesic_distance_goes_through_the_door(sim_env):
    spec = _two_rooms()
    env = sim_env
    env.reset(_episode(spec, (2.0, 0.6 + 0.0), 0.0, (6.0, 3.2)), scene=spec)
    # from (3.0, 3.2) the straight line to the goal hits the wall above the doorway: the path
    # dips to z <= 2.3 at x = 4 (0.4 m clearance from the jamb at z = 2.7)
    via_door = math.hypot(1.0, 0.9) + math.hypot(2.0, 0.9)
    d = env.geodesic_distance(np.array([3.0, 0.0, 3.2]))
    assert via_door - 0.05 <= d <= via_door * 1.06
    # from the corner of room 0 near z = 0 it must detour to the doorway (z in [1.5, 2.7])
    d = env.geodesic_distance(np.array([3.5, 0.0, 0.5]))
    assert d > math.hypot(2.5, 2.7) + 0.1
    assert env.geodesic_distance(np.array([6.0, 0.0, 3.2])) < 0.1


def test_snapshot_restore_is_bit_identical(sim_env, small_house):
    env = sim_env
    grid = OccupancyGrid.build(small_house, margin=0.2)
    cells = grid.free_cells()
    start, goal = cells[0], cells[-1]
    env.reset(_episode(small_house, start, 0.3, goal), scene=small_house)
    rng = np.random.default_rng(3)
    for a in rng.integers(1, 4, size=5):
        env.step(int(a))
    state = env.snapshot()
    original = [int(a) for a in rng.integers(1, 4, size=12)]
    other = [int(a) for a in rng.integers(1, 4, size=12)]

    def replay(actions):
        out = []
        for a in actions:
            o = env.step(a)
            out.append((o.rgb.copy(), o.depth.copy(), o.boxes.copy(), o.visible.copy(), o.position.copy(), o.yaw))
        return out

    first = replay(original)
    env.restore(state)
    replay(other)
    restored = env.restore(state)
    assert restored.step == state.step
    second = replay(original)
    for a, b in zip(first, second):
        for x, y in zip(a, b):
            assert np.array_equal(np.asarray(x), np.asarray(y))
