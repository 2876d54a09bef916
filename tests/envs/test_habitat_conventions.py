"""Habitat adapter, the parts that need no simulator: the missing-simulator error, rotation,
heading and camera conventions, the action mapping, intrinsics from HFOV, task presets,
semantic mask -> boxes by category, observations from sensor arrays, the waypoint cursor."""

from __future__ import annotations

import math
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from finevln.core.actions import Action
from finevln.core.config import ConfigError
from finevln.envs import ENVS, make_env
from finevln.envs.habitat import geometry
from finevln.envs.habitat.config import (HABITAT_ACTIONS, HabitatUnavailableError, habitat_sim_available,
                                         intrinsics_from_hfov, task_config)
from finevln.envs.habitat.env import HabitatNavEnv, observation_from_sensors
from finevln.envs.habitat.follower import WaypointCursor
from finevln.envs.habitat.semantics import boxes_by_category, category_table, scene_instances
from finevln.envs.miniworld.env import camera_pose as miniworld_camera_pose


def test_habitat_is_in_the_table_and_importing_envs_does_not_import_habitat_sim():
    assert ENVS["habitat"] is HabitatNavEnv and hasattr(HabitatNavEnv, "from_data_root")
    code = "import sys, finevln.envs; assert 'habitat_sim' not in sys.modules and 'habitat' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.skipif(habitat_sim_available(), reason="habitat-sim is installed here")
def test_missing_habitat_sim_says_how_to_install_it(tmp_path):
    with pytest.raises(HabitatUnavailableError, match=r"conda install habitat-sim.*-c conda-forge -c aihabitat") as e:
        make_env(None, name="habitat", scenes_dir=tmp_path)
    assert isinstance(e.value, ImportError) and "0.3" in str(e.value)


def test_habitat_needs_a_scene_directory_and_known_options(tmp_path):
    with pytest.raises(ConfigError, match="scenes_dir"):
        make_env(None, name="habitat")
    with pytest.raises(ConfigError, match="unknown field.*habitat.hfov"):
        task_config("r2r", hfov=90)
    with pytest.raises(ConfigError, match="task 'cvdn' is unknown; known tasks: r2r, rxr"):
        task_config("cvdn")


def test_task_presets_follow_vlnce_configs():
    r2r, rxr = task_config("r2r"), task_config("rxr")
    assert (r2r.forward_step_m, r2r.turn_step_deg, r2r.success_distance, r2r.max_steps) == (0.25, 15.0, 3.0, 500)
    assert (r2r.width, r2r.height, r2r.hfov_deg, r2r.sensor_height_m, r2r.allow_sliding) == (224, 224, 90.0, 1.25, True)
    assert r2r.camera_key == "125cm_0deg"  # InternData-N1's R2R camera
    assert (rxr.turn_step_deg, rxr.hfov_deg, rxr.width, rxr.height, rxr.sensor_height_m) == (30.0, 79.0, 640, 480, 0.88)
    assert (rxr.min_depth_m, rxr.max_depth_m, rxr.allow_sliding) == (0.5, 5.0, False)


def test_action_mapping_is_vlnce():
    assert {int(a): n for a, n in HABITAT_ACTIONS.items()} == {0: "stop", 1: "move_forward", 2: "turn_left", 3: "turn_right"}


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, 2.5, -1.2, math.pi])
def test_quaternion_heading_and_yaw(yaw):
    q = geometry.yaw_to_quaternion(yaw)  # [x, y, z, w], a rotation about +y only
    assert q[0] == 0.0 and q[2] == 0.0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(geometry.heading_vector(q), [math.cos(yaw), 0.0, -math.sin(yaw)], atol=1e-12)
    assert abs(math.remainder(geometry.yaw_of(q) - yaw, 2 * math.pi)) < 1e-12


def test_identity_faces_minus_z_and_turning_left_is_counter_clockwise():
    ident = [0.0, 0.0, 0.0, 1.0]
    np.testing.assert_allclose(geometry.heading_vector(ident), [0.0, 0.0, -1.0])
    assert abs(geometry.yaw_of(ident) - math.pi / 2) < 1e-12
    # habitat's turn_left rotates about +y by +angle: from -z towards -x
    half = math.radians(15) / 2
    left = [0.0, math.sin(half), 0.0, math.cos(half)]
    np.testing.assert_allclose(geometry.heading_vector(left), [-math.sin(2 * half), 0.0, -math.cos(2 * half)], atol=1e-12)
    assert abs(geometry.yaw_of(left) - (math.pi / 2 + math.radians(15))) < 1e-12


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.0])
def test_camera_to_world_is_opencv_and_matches_the_embedded_env(yaw):
    pos = np.array([1.0, 0.2, -3.0])
    pose = geometry.agent_camera_pose(pos, yaw, 1.25)
    np.testing.assert_allclose(pose, miniworld_camera_pose(pos, yaw, 1.25), atol=1e-12)
    np.testing.assert_allclose(pose[:3, 1], [0.0, -1.0, 0.0], atol=1e-12)  # y down
    np.testing.assert_allclose(pose[:3, 3], pos + [0.0, 1.25, 0.0])
    # a point 2 m ahead projects onto the principal point
    K = intrinsics_from_hfov(224, 224, 90.0)
    world = pose[:3, 3] + 2.0 * np.array([math.cos(yaw), 0.0, -math.sin(yaw)])
    cam = np.linalg.inv(pose) @ np.append(world, 1.0)
    np.testing.assert_allclose((K @ cam[:3])[:2] / cam[2], [112.0, 112.0], atol=1e-9)


def test_camera_pose_of_a_pitched_sensor():
    pitch = math.radians(-30)  # look down: rotation about +x by -30 deg
    q = [math.sin(pitch / 2), 0.0, 0.0, math.cos(pitch / 2)]
    pose = geometry.camera_pose([0, 1, 0], q)
    np.testing.assert_allclose(pose[:3, 2], [0.0, math.sin(pitch), -math.cos(pitch)], atol=1e-12)  # forward, downwards


def test_intrinsics_from_hfov():
    K = intrinsics_from_hfov(640, 480, 79.0)
    f = 320 / math.tan(math.radians(39.5))
    np.testing.assert_allclose(K, [[f, 0, 320], [0, f, 240], [0, 0, 1]])
    # a ray at half the HFOV lands on the image edge
    assert abs(K[0, 0] * math.tan(math.radians(39.5)) + K[0, 2] - 640) < 1e-9
    np.testing.assert_allclose(intrinsics_from_hfov(256, 256, 90.0)[0, 0], 128.0)


def test_semantic_mask_to_boxes_by_category():
    objs = [SimpleNamespace(semantic_id=1, category=SimpleNamespace(name=lambda: "chair"), id="0_0_1"),
            SimpleNamespace(semantic_id=2, category=SimpleNamespace(name=lambda: "chair"), id="0_0_2"),
            SimpleNamespace(semantic_id=3, category=SimpleNamespace(name=lambda: "Wall"), id="0_0_3"),
            SimpleNamespace(id="0_1_7", category=SimpleNamespace(name=lambda: "sofa")),  # no semantic_id: from id
            SimpleNamespace(semantic_id=9, category=None, id="0_0_9"),
            None]
    inst = scene_instances(SimpleNamespace(objects=objs))
    assert inst == [(1, "chair"), (2, "chair"), (3, "Wall"), (7, "sofa")]
    table = category_table(inst, ignore=("wall", "floor"))
    assert table.names == ("chair", "sofa") and table.entity_names() == {0: "chair", 1: "sofa"}
    mask = np.zeros((10, 12), np.uint32)
    mask[1:3, 1:3] = 1  # small chair
    mask[4:9, 5:11] = 2  # large chair: its box wins
    mask[0:10, 11] = 3  # wall: ignored
    mask[0, 0] = 7  # one sofa pixel: below min_pixels
    mask[9, 0] = 42  # an id the scene does not list
    boxes, visible = boxes_by_category(mask, table, min_pixels=2)
    assert visible.tolist() == [True, False]
    np.testing.assert_array_equal(boxes, [[5, 4, 11, 9], [0, 0, 0, 0]])
    boxes, visible = boxes_by_category(mask, table, min_pixels=1)
    np.testing.assert_array_equal(boxes[1], [0, 0, 1, 1])
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        boxes_by_category(mask[None], table)


def test_observation_from_sensor_arrays():
    cfg = task_config("rxr", width=8, height=6, min_visible_pixels=4)
    table = category_table([(5, "table")])
    sem = np.zeros((6, 8), np.uint32)
    sem[2:4, 3:6] = 5
    depth = np.full((6, 8), 7.0, np.float32)
    depth[0, 0] = 0.1
    rgba = np.zeros((6, 8, 4), np.uint8)
    rgba[..., 0] = 200
    yaw = 0.7
    q = geometry.yaw_to_quaternion(yaw)
    state = SimpleNamespace(position=np.array([1.0, 0.0, 2.0]), rotation=q, sensor_states={})
    obs = observation_from_sensors({"rgb": rgba, "depth": depth, "semantic": sem}, state, lambda r: r, cfg, table, 3)
    assert obs.rgb.shape == (6, 8, 3) and (obs.rgb[..., 0] == 200).all()
    assert obs.depth.max() == 5.0 and obs.depth.min() == 0.5  # clipped to RxR's 0.5-5 m
    assert abs(obs.yaw - yaw) < 1e-12 and obs.step == 3
    np.testing.assert_allclose(obs.pose, geometry.agent_camera_pose([1.0, 0.0, 2.0], yaw, 0.88), atol=1e-12)
    np.testing.assert_array_equal(obs.boxes, [[3, 2, 6, 4]])
    assert obs.visible.tolist() == [True]
    assert obs.entity_ids.tolist() == [0]
    sensor = SimpleNamespace(position=np.array([1.0, 0.88, 2.0]), rotation=q)
    state.sensor_states = {"rgb": sensor}
    obs2 = observation_from_sensors({"rgb": rgba, "depth": depth}, state, lambda r: r, cfg, table, 0)
    np.testing.assert_allclose(obs2.pose, obs.pose, atol=1e-12)
    assert obs2.visible.tolist() == [False]


def test_waypoint_cursor():
    cur = WaypointCursor(np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]]), radius=0.5)
    assert cur.advance(np.array([0.0, 0, 0])) == 0
    assert cur.advance(np.array([0.9, 0.3, 0])) == 1  # height is ignored
    assert cur.advance(np.array([3.0, 0, 0])) == 2  # the goal is never passed
    cur.skip()
    assert cur.index == 2 and cur.at_goal_leg and len(cur.remaining()) == 1
    with pytest.raises(ValueError):
        WaypointCursor(np.zeros((0, 3)), 0.5)


def test_action_values_are_core_actions():
    assert set(HABITAT_ACTIONS) == set(Action)
