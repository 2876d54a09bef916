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


@dataclass(frozen=True)
class Decision:
    """What the expert does at the agent's current pose."""

    action: int
    waypoint: tuple[float, float, float]  # (x, z, yaw) it is steering to
    phase: str  # "on leg 0" / "facing landmark 7" / "at the goal": what a step-limit message names


@dataclass
class ExpertState:
    """Everything the expert remembers along one route: the leg it is on, the path it follows, a
    contact to back off from, the landmarks seen so far. ``copy.deepcopy`` forks it (a look-ahead
    from a visited state)."""

    leg: int = 0
    phase: str = "pursue"  # "pursue" the leg's approach point, "face" its landmark, "done" (STOP)
    path: np.ndarray | None = None
    blocked: int = 0
    escape: np.ndarray | None = None
    seen: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    index: dict[int, int] = field(default_factory=dict)  # entity id -> column of the observation's boxes
    face_turns: int = 0  # turns made while facing (the expert's own)
    face_until_seen: bool = False
    face_from: np.ndarray | None = None  # where facing began: leaving it means pursuing the leg again
    last_position: np.ndarray | None = None  # (x, z) when the last decision was made
    failure: str = ""  # why it gave up ("blocked at ..."); "" while it can go on


class Expert:
    """Drives ``env`` along ``route``; ``grid`` is the planner grid (with a safety margin).

    ``run`` drives the env itself. ``start`` / ``decide`` / ``observe`` give the same expert one
    step at a time while someone else may choose what is executed (DAgger): ``decide`` is the
    action at the agent's current pose, ``observe`` tells the expert what was executed and what
    was seen. A displacement it did not make (while facing, or after its STOP was not taken)
    sends it back to pursuing the leg; contacts count only for its own FORWARD steps. Driven by
    its own decisions it is ``run`` exactly."""

    def __init__(self, env: MiniWorldNavEnv, grid: OccupancyGrid, max_steps: int | None = None) -> None:
        self.env = env
        self.grid = grid
        self.max_steps = max_steps if max_steps is not None else env.config.max_steps
        self.half_turn = math.radians(env.config.turn_step_deg) / 2 + 1e-9
        self.turn_threshold = math.radians(env.config.turn_step_deg) * TURN_HYSTERESIS
        self.face_limit = int(math.ceil(math.pi / (2 * self.half_turn))) + 1

    def run(self, route: Route) -> ExpertTrace:
        """The env must already be reset to the route's start."""
        env, trace = self.env, ExpertTrace()
        obs = env.observe()
        state = self.start(route, obs)
        while True:
            decision = self.decide(route, state)
            if decision is None:
                trace.failure = state.failure
                return trace
            trace.observations.append(obs)
            trace.actions.append(int(decision.action))
            trace.waypoints.append(decision.waypoint)
            if decision.action == Action.STOP:
                trace.reached = True
                return trace
            if len(trace.actions) >= self.max_steps:
                trace.failure = f"step limit ({self.max_steps}) {decision.phase}"
                return trace
            obs = env.step(decision.action)
            self.observe(route, state, decision, decision.action, obs)

    def start(self, route: Route, obs: Observation) -> ExpertState:
        """The expert at the start of ``route``, having seen ``obs``."""
        state = ExpertState(index={int(e): i for i, e in enumerate(obs.entity_ids)},
                            seen=np.asarray(obs.visible, bool).copy())
        self._begin_leg(route, state, 0)
        return state

    def _begin_leg(self, route: Route, state: ExpertState, leg: int) -> None:
        state.leg, state.phase = leg, "pursue" if leg < len(route.landmark_ids) else "done"
        state.path = route.legs[leg] if leg < len(route.legs) else None
        state.blocked, state.escape = 0, None

    def _replan(self, goal: np.ndarray, p: np.ndarray) -> np.ndarray:
        return smooth_path(self.grid, self.grid.distance_field(*goal).path_from(*p))

    def decide(self, route: Route, state: ExpertState) -> Decision | None:
        """The expert's action at the agent's current pose (None once it gave up: ``state.failure``)."""
        env = self.env
        while not state.failure:
            p = env.position[[0, 2]]
            state.last_position = p
            if state.phase == "done":
                return Decision(int(Action.STOP), (float(p[0]), float(p[1]), float(env.yaw)), "at the goal")
            lm_id = route.landmark_ids[state.leg]
            goal = np.asarray(route.subgoals[state.leg], dtype=float)
            if state.phase == "pursue":
                if np.linalg.norm(goal - p) <= ARRIVE_M:
                    self._arrive(route, state, p)
                    continue
                if state.escape is not None and np.linalg.norm(state.escape - p) <= 0.1:
                    state.escape = None
                    state.path = self._replan(goal, p)
                if state.escape is not None:
                    carrot = state.escape
                else:
                    carrot, off = _carrot(state.path, p, LOOKAHEAD_M)
                    if off > REPLAN_M:
                        state.path = self._replan(goal, p)
                        carrot, off = _carrot(state.path, p, LOOKAHEAD_M)
                want = heading_to(p, carrot)
                err = wrap_angle(want - env.yaw)
                if abs(err) > (self.half_turn if state.escape is not None else self.turn_threshold):
                    action = Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT
                else:
                    step = env.config.forward_step_m
                    nxt = p + step * np.array([math.cos(env.yaw), -math.sin(env.yaw)])
                    if np.linalg.norm(goal - p) < step and np.linalg.norm(goal - nxt) >= np.linalg.norm(goal - p):
                        self._arrive(route, state, p)  # within one step and stepping would not help
                        continue
                    action = Action.MOVE_FORWARD
                return Decision(int(action), (float(carrot[0]), float(carrot[1]), float(want)), f"on leg {state.leg}")
            # facing the leg's landmark (until it is seen, or until facing it at the goal)
            if not np.array_equal(p, state.face_from):
                state.phase = "pursue"  # moved by someone else: reach the approach point again
                continue
            spec = env.spec.entity(lm_id)
            want = heading_to(p, np.array([spec.position[0], spec.position[2]]))
            err = wrap_angle(want - env.yaw)
            if state.face_turns >= self.face_limit or (state.face_until_seen and state.seen[state.index[lm_id]]) \
                    or abs(err) <= self.half_turn:
                self._begin_leg(route, state, state.leg + 1)
                continue
            action = Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT
            return Decision(int(action), (float(p[0]), float(p[1]), float(want)), f"facing landmark {lm_id}")
        return None

    def _arrive(self, route: Route, state: ExpertState, p: np.ndarray) -> None:
        """At the leg's approach point: face its landmark if it is the goal or not seen yet, else
        take the next leg."""
        lm_id = route.landmark_ids[state.leg]
        last = state.leg == len(route.landmark_ids) - 1
        if last or not state.seen[state.index[lm_id]]:
            state.phase, state.face_turns, state.face_until_seen, state.face_from = "face", 0, not last, p.copy()
        else:
            self._begin_leg(route, state, state.leg + 1)

    def observe(self, route: Route, state: ExpertState, decision: Decision, executed: int, obs: Observation) -> None:
        """After the env stepped from the pose of ``decision`` with ``executed`` (the expert's
        own action or another one; -1 for a continuous move) and showed ``obs``."""
        env = self.env
        state.seen |= np.asarray(obs.visible, bool)
        own = int(executed) == int(decision.action)
        if decision.action == Action.STOP:
            if not own:  # its STOP was not taken: reach the goal and face it again
                self._begin_leg(route, state, len(route.landmark_ids) - 1)
            return
        if state.phase == "face":
            state.face_turns += int(own)
            return
        if not (own and decision.action == Action.MOVE_FORWARD):
            return
        p = state.last_position
        if np.linalg.norm(env.position[[0, 2]] - p) < 0.05:
            state.blocked += 1  # against a corner: back off to the nearest cell with clearance
            if state.blocked > 3:
                state.failure = f"blocked at {p.round(2).tolist()} on leg {state.leg}"
                return
            here = env.position[[0, 2]]
            cell = self.grid.nearest_free_cell(*here, max_radius_m=1.0)
            if cell is not None:  # at least 0.3 m away from the contact, towards clearance
                away = self.grid.center_of(*cell) - here
                state.escape = here + away / max(np.linalg.norm(away), 1e-9) * max(np.linalg.norm(away), 0.3)
        else:
            state.blocked = 0
