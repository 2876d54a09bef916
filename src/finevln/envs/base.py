"""The ``NavEnv`` protocol: what every navigation environment offers (the embedded
MiniWorld houses, a Habitat VLN-CE adapter, or a user's own).

Conventions (shared with Habitat / VLN-CE): y is up; positions are ``[x, y, z]`` of the
agent's base on the floor (y = 0 in the embedded houses); yaw is a rotation about +y in
radians, MiniWorld's ``agent.dir``, facing ``(cos yaw, 0, -sin yaw)``. Camera poses are
4x4 camera-to-world matrices in the OpenCV camera convention (x right, y down, z forward).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from finevln.core.actions import Observation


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
