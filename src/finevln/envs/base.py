"""The ``NavEnv`` protocol: what every navigation environment offers (the embedded
MiniWorld houses, a Habitat VLN-CE adapter, or a user's own).

Conventions (shared with Habitat / VLN-CE): y is up; positions are ``[x, y, z]`` of the
agent's base on the floor (y = 0 in the embedded houses); yaw is a rotation about +y in
radians, MiniWorld's ``agent.dir``, facing ``(cos yaw, 0, -sin yaw)``. Camera poses are
4x4 camera-to-world matrices in the OpenCV camera convention (x right, y down, z forward).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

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
    boxes: np.ndarray  # (E, 4) float32 pixel xyxy of every named entity; zeros where not visible
    visible: np.ndarray  # (E,) bool, entity visible (occlusion-tested) in this frame
    entity_ids: np.ndarray  # (E,) int64, ids matching Episode.entities / scene entities
    step: int = 0


@runtime_checkable
class NavEnv(Protocol):
    """A navigation environment. One instance per process for MiniWorld (shared GL state)."""

    def reset(self, episode: Any) -> Observation:
        """Place the agent at the episode's start (building its scene if needed)."""

    def step(self, action: int) -> Observation:
        """Apply one discrete action (``Action``). STOP marks the episode done."""

    def move(self, forward_m: float, turn_rad: float) -> Observation:
        """Continuous motion for trajectory policies: turn by ``turn_rad`` (positive = left),
        then move ``forward_m`` along the new heading, with collision handling."""

    def geodesic_distance(self, position: np.ndarray | None = None) -> float:
        """Shortest-path distance (metres) from ``position`` (default: the agent) to the goal."""

    def snapshot(self) -> Any:
        """Full simulator state, so ``restore`` replays any other actions bit-identically."""

    def restore(self, state: Any) -> Observation:
        """Return to a ``snapshot`` and give the observation there."""

    @property
    def done(self) -> bool:
        """True once STOP was called or the step limit was reached."""

    def close(self) -> None: ...
