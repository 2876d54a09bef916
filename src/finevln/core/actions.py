"""Actions and observations shared by every environment, dataset and policy (bottom layer:
imports nothing of finevln).

Conventions (shared with Habitat / VLN-CE): y is up; positions are ``[x, y, z]`` of the
agent's base on the floor; yaw is a rotation about +y in radians, facing
``(cos yaw, 0, -sin yaw)``. Camera poses are 4x4 camera-to-world matrices in the OpenCV camera
convention (x right, y down, z forward).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class Action(enum.IntEnum):
    """VLN-CE discrete actions (FORWARD 0.25 m, TURN 15 degrees)."""

    STOP = 0
    MOVE_FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3


NUM_ACTIONS = 4
FORWARD_STEP_M = 0.25
TURN_STEP_DEG = 15.0


@dataclass
class Observation:
    """One egocentric observation."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metric z-depth in metres
    pose: np.ndarray  # (4, 4) float64 camera-to-world (OpenCV camera axes)
    intrinsics: np.ndarray  # (3, 3) float64 pinhole K
    position: np.ndarray  # (3,) float64 agent base [x, y, z]
    yaw: float  # radians
    # Simulator-only fields (None from a real robot or an env without instance masks): the boxes of
    # every named entity, which the simulator detector and the simulator world model read.
    boxes: np.ndarray | None = None  # (E, 4) float32 pixel xyxy of every named entity; zeros where not visible
    visible: np.ndarray | None = None  # (E,) bool, entity visible (occlusion-tested) in this frame
    entity_ids: np.ndarray | None = None  # (E,) int64, ids matching Episode.entities / scene entities
    step: int = 0

    @property
    def has_instance_boxes(self) -> bool:
        """Whether the simulator's per-entity boxes came with this observation."""
        return self.boxes is not None and self.visible is not None and self.entity_ids is not None
