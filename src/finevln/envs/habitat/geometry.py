"""Habitat's rotation and camera conventions, in plain numpy (no habitat-sim needed).

- Habitat is y-up; an agent at the identity rotation faces -z (habitat-sim's ``FRONT``).
  Episode files store rotations as [x, y, z, w] (``start_rotation``); habitat-sim's
  ``AgentState.rotation`` is a numpy-quaternion (w, x, y, z), converted with
  ``habitat_sim.utils.common.quat_from_coeffs`` / ``quat_to_coeffs`` ([x, y, z, w]).
- finevln's yaw faces (cos yaw, 0, -sin yaw) (``core/actions.py``), so a Habitat heading theta
  (rotation about +y) is yaw = theta + pi / 2 (``datasets.vlnce.quaternion_to_yaw``).
- Habitat cameras use OpenGL axes (x right, y up, looking down -z); finevln's poses are
  camera-to-world in OpenCV axes (x right, y down, z forward): R_cv = R_gl @ diag(1, -1, -1).
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from finevln.datasets.vlnce import quaternion_to_yaw, yaw_to_quaternion

GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def rotation_matrix(q_xyzw: Iterable[float]) -> np.ndarray:
    """3x3 rotation of a unit quaternion given as [x, y, z, w] (normalised here)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 0.0:
        raise ValueError("zero quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def heading_vector(q_xyzw: Iterable[float]) -> np.ndarray:
    """Where an agent with this rotation faces: its rotated -z axis."""
    return rotation_matrix(q_xyzw) @ np.array([0.0, 0.0, -1.0])


def camera_pose(position: Iterable[float], q_xyzw: Iterable[float]) -> np.ndarray:
    """4x4 camera-to-world in OpenCV axes of a Habitat sensor at world ``position`` with world
    rotation ``q_xyzw`` (a sensor state's position and rotation)."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_matrix(q_xyzw) @ GL_TO_CV
    pose[:3, 3] = np.asarray(list(position), dtype=np.float64)
    return pose


def agent_camera_pose(position: Iterable[float], yaw: float, sensor_height_m: float) -> np.ndarray:
    """The pose of a level camera ``sensor_height_m`` above an agent at ``position`` with ``yaw``
    (the sensor spec's position [0, h, 0] in the agent frame)."""
    p = np.asarray(list(position), dtype=np.float64) + np.array([0.0, sensor_height_m, 0.0])
    return camera_pose(p, yaw_to_quaternion(yaw))


def yaw_of(q_xyzw: Iterable[float]) -> float:
    return quaternion_to_yaw(q_xyzw)


def heading_after(yaw: float, forward_m: float) -> np.ndarray:
    """Displacement [dx, 0, dz] of ``forward_m`` along ``yaw``."""
    return np.array([math.cos(yaw) * forward_m, 0.0, -math.sin(yaw) * forward_m])


__all__ = ["GL_TO_CV", "agent_camera_pose", "camera_pose", "heading_after", "heading_vector", "quaternion_to_yaw",
           "rotation_matrix", "yaw_of", "yaw_to_quaternion"]
