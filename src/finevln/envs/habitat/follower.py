"""The reference-path expert's bookkeeping: which waypoint of the route to head for next
(pure; the actions themselves come from habitat-sim's greedy geodesic follower)."""

from __future__ import annotations

import numpy as np


class WaypointCursor:
    """Waypoints of a route, consumed in order: a waypoint is passed once the agent is within
    ``radius`` metres of it (floor-plane distance) or the follower reports it reached; the
    last one is the goal and is never skipped past."""

    def __init__(self, waypoints: np.ndarray, radius: float) -> None:
        self.waypoints = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
        if len(self.waypoints) == 0:
            raise ValueError("a route needs at least one waypoint (the goal)")
        self.radius = float(radius)
        self.index = 0

    def advance(self, position: np.ndarray) -> int:
        """Skip every leading waypoint already within the radius; returns the current index.
        A later waypoint within reach (the goal included) passes the ones before it."""
        p = np.asarray(position, dtype=np.float64)
        d = np.linalg.norm(self.waypoints[:, [0, 2]] - p[[0, 2]], axis=1)
        near = np.nonzero(d[self.index:] <= self.radius)[0]
        if len(near):
            self.index = min(self.index + int(near[-1]) + 1, len(self.waypoints) - 1)
        return self.index

    def skip(self) -> None:
        self.index = min(self.index + 1, len(self.waypoints) - 1)

    def remaining(self) -> list[np.ndarray]:
        return [w for w in self.waypoints[self.index:]]

    @property
    def at_goal_leg(self) -> bool:
        return self.index == len(self.waypoints) - 1
