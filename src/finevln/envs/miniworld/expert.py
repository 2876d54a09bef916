"""The shortest-path expert: follows a route's legs (geodesic shortest paths on the planner
grid, string-pulled) with VLN-CE's discrete actions, FORWARD 0.25 m and TURN 15 degrees.

Control: a pure-pursuit carrot 0.6 m ahead on the current leg; turn while the heading error
exceeds 3/4 of a turn step (hysteresis against zigzagging), else step forward. At an intermediate landmark that has not been
seen yet the expert glances towards it (as a person does when told to pass it); at the goal
it turns to face the goal landmark and calls STOP. Frame t is the observation before action
t; the last action is STOP (``finevln.core.episodes``). The expert also records, per frame,
the continuous waypoint it is steering to (x, z, yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from finevln.core.actions import Action, Observation
from finevln.envs.miniworld.grid import OccupancyGrid, smooth_path
from finevln.envs.miniworld.env import MiniWorldNavEnv, wrap_angle
from finevln.envs.miniworld.routes import Route

LOOKAHEAD_M = 0.6
# turn only when the heading error exceeds 3/4 of a turn step: with half a step, a carrot
# direction halfway between two reachable headings made the expert zigzag (L, F, R, F, ...)
TURN_HYSTERESIS = 0.75
ARRIVE_M = 0.2  # close enough to an approach point
REPLAN_M = 0.35  # off the leg by more than this: plan again from here


@dataclass
class ExpertTrace:
    observations: list[Observation] = field(default_factory=list)  # frame t, before action t
    actions: list[int] = field(default_factory=list)  # same length; last = STOP
    waypoints: list[tuple[float, float, float]] = field(default_factory=list)  # (x, z, yaw) per frame
    reached: bool = False
    failure: str = ""

    @property
    def positions(self) -> np.ndarray:
        return np.asarray([o.position for o in self.observations])


def heading_to(src: np.ndarray, dst: np.ndarray) -> float:
    """Yaw facing from (x, z) ``src`` to ``dst`` (MiniWorld: direction (cos, -sin))."""
    return math.atan2(-(dst[1] - src[1]), dst[0] - src[0])


def _carrot(path: np.ndarray, p: np.ndarray, lookahead: float) -> tuple[np.ndarray, float]:
    """Point ``lookahead`` ahead of p's projection on the polyline, and p's distance to it."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    closest = a + t[:, None] * ab
    d = np.linalg.norm(closest - p, axis=1)
    j = int(np.argmin(d))
    lengths = np.linalg.norm(ab, axis=1)
    s = float(np.concatenate([[0.0], np.cumsum(lengths)])[j] + t[j] * lengths[j]) + lookahead
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    if s >= cum[-1]:
        return path[-1].copy(), float(d[j])
    k = int(np.searchsorted(cum, s, side="right") - 1)
    frac = (s - cum[k]) / max(lengths[k], 1e-12)
    return a[k] + frac * ab[k], float(d[j])


class Expert:
    """Drives ``env`` along ``route``; ``grid`` is the planner grid (with a safety margin)."""

    def __init__(self, env: MiniWorldNavEnv, grid: OccupancyGrid, max_steps: int | None = None) -> None:
        self.env = env
        self.grid = grid
        self.max_steps = max_steps if max_steps is not None else env.config.max_steps
        self.half_turn = math.radians(env.config.turn_step_deg) / 2 + 1e-9
        self.turn_threshold = math.radians(env.config.turn_step_deg) * TURN_HYSTERESIS

    def run(self, route: Route) -> ExpertTrace:
        """The env must already be reset to the route's start."""
        env, trace = self.env, ExpertTrace()
        obs = env.observe()
        index = {int(e): i for i, e in enumerate(obs.entity_ids)}
        seen = np.zeros(len(obs.entity_ids), dtype=bool)
        seen |= obs.visible
        pending_obs = obs

        def act(action: int, waypoint: tuple[float, float, float]) -> bool:
            nonlocal pending_obs, seen
            trace.observations.append(pending_obs)
            trace.actions.append(int(action))
            trace.waypoints.append(waypoint)
            if action == Action.STOP or len(trace.actions) >= self.max_steps:
                return False
            pending_obs = env.step(action)
            seen |= pending_obs.visible
            return True

        for leg_i, (lm_id, target) in enumerate(zip(route.landmark_ids, route.subgoals)):
            goal = np.asarray(target, dtype=float)
            path = route.legs[leg_i]
            blocked = 0
            escape: np.ndarray | None = None  # after a contact: first back off to this free cell
            while True:
                p = env.position[[0, 2]]
                if np.linalg.norm(goal - p) <= ARRIVE_M:
                    break
                if escape is not None and np.linalg.norm(escape - p) <= 0.1:
                    escape = None
                    path = smooth_path(self.grid, self.grid.distance_field(*goal).path_from(*p))
                if escape is not None:
                    carrot = escape
                else:
                    carrot, off = _carrot(path, p, LOOKAHEAD_M)
                    if off > REPLAN_M:
                        path = smooth_path(self.grid, self.grid.distance_field(*goal).path_from(*p))
                        carrot, off = _carrot(path, p, LOOKAHEAD_M)
                want = heading_to(p, carrot)
                err = wrap_angle(want - env.yaw)
                if abs(err) > (self.half_turn if escape is not None else self.turn_threshold):
                    action = Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT
                else:
                    step = env.config.forward_step_m
                    nxt = p + step * np.array([math.cos(env.yaw), -math.sin(env.yaw)])
                    if np.linalg.norm(goal - p) < step and np.linalg.norm(goal - nxt) >= np.linalg.norm(goal - p):
                        break  # within one step and stepping would not help
                    action = Action.MOVE_FORWARD
                if not act(action, (float(carrot[0]), float(carrot[1]), float(want))):
                    trace.failure = f"step limit ({self.max_steps}) on leg {leg_i}"
                    return trace
                if action == Action.MOVE_FORWARD and np.linalg.norm(env.position[[0, 2]] - p) < 0.05:
                    blocked += 1  # against a corner: back off to the nearest cell with clearance
                    if blocked > 3:
                        trace.failure = f"blocked at {p.round(2).tolist()} on leg {leg_i}"
                        return trace
                    here = env.position[[0, 2]]
                    cell = self.grid.nearest_free_cell(*here, max_radius_m=1.0)
                    if cell is not None:  # at least 0.3 m away from the contact, towards clearance
                        away = self.grid.center_of(*cell) - here
                        escape = here + away / max(np.linalg.norm(away), 1e-9) * max(np.linalg.norm(away), 0.3)
                elif action == Action.MOVE_FORWARD:
                    blocked = 0
            last = leg_i == len(route.landmark_ids) - 1
            if last or not seen[index[lm_id]]:
                if not self._face(route, lm_id, index, act, seen, until_seen=not last):
                    trace.failure = f"step limit ({self.max_steps}) facing landmark {lm_id}"
                    return trace
        p = env.position[[0, 2]]
        act(Action.STOP, (float(p[0]), float(p[1]), float(env.yaw)))
        trace.reached = True
        return trace

    def _face(self, route: Route, lm_id: int, index: dict[int, int], act, seen: np.ndarray, until_seen: bool) -> bool:
        """Turn towards a landmark (until it is seen, or until facing it for the goal)."""
        env = self.env
        spec = env.spec.entity(lm_id)
        centre = np.array([spec.position[0], spec.position[2]])
        for _ in range(int(math.ceil(math.pi / (2 * self.half_turn))) + 1):
            p = env.position[[0, 2]]
            want = heading_to(p, centre)
            err = wrap_angle(want - env.yaw)
            if (until_seen and seen[index[lm_id]]) or abs(err) <= self.half_turn:
                return True
            action = Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT
            if not act(action, (float(p[0]), float(p[1]), float(want))):
                return False
        return True
