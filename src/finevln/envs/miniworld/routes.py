"""Routes: a start pose and an ordered list of 1 to 4 landmarks, each reached at an approach
point next to it, the last one being the goal. Pure numpy on the planner's occupancy grid.

Landmarks are chosen so that the route reads naturally: the goal landmark first (preferably
in another room than the start), then intermediate landmarks near the shortest path to it,
in the order the path meets them; if too few lie near the path, others are added as
detours while the route stays under ``max_detour`` times the direct length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np

from finevln.core.config import Fraction, NonNegFloat, PosFloat, PosInt, Range, Rule
from finevln.envs.miniworld.grid import DistanceField, OccupancyGrid, polyline_length, smooth_path
from finevln.datasets.scenes import EntitySpec, SceneSpec


@dataclass(frozen=True)
class RouteConfig:
    min_landmarks: PosInt = 1
    max_landmarks: int = 4
    # approach points lie approach_min..approach_max from the landmark's surface ("next to
    # it"); small landmarks are then below the 60-degree view, so they must have been seen
    # on the way (the generator checks that every landmark is visible in some frame)
    approach_min: PosFloat = 0.45
    approach_max: float = 1.15
    min_leg: NonNegFloat = 1.0  # each leg walks at least this far (no landmark "passed" at the start)
    near_path: float = 1.6  # an intermediate landmark "on the way" is this close to the path
    max_detour: Annotated[float, Range(ge=1)] = 1.8  # route length <= max_detour * direct start-goal geodesic + 3 m
    min_length: NonNegFloat = 3.0  # geodesic start -> goal, metres
    max_length: float = 40.0
    other_room_prob: Fraction = 0.75  # start outside the goal landmark's room

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("min_landmarks", lambda c: c.min_landmarks <= c.max_landmarks,
             "must be <= max_landmarks, got {min_landmarks}, {max_landmarks}"),
        Rule("approach_min", lambda c: c.approach_min < c.approach_max,
             "must be < approach_max, got {approach_min}, {approach_max}"),
        Rule("max_length", lambda c: c.max_length > c.min_length, "must exceed min_length, got {min_length}, {max_length}"),
    )


@dataclass(frozen=True)
class Route:
    scene_id: str
    start: tuple[float, float]  # (x, z)
    start_yaw: float
    landmark_ids: tuple[int, ...]  # in route order; the last is the goal landmark
    subgoals: tuple[tuple[float, float], ...]  # approach point per landmark
    legs: tuple[np.ndarray, ...]  # smoothed (K, 2) path per leg, start -> subgoal 0 -> ...
    direct_length: float  # geodesic start -> goal

    @property
    def goal(self) -> tuple[float, float]:
        return self.subgoals[-1]

    @property
    def length(self) -> float:
        return float(sum(polyline_length(leg) for leg in self.legs))


def approach_cells(grid: OccupancyGrid, entity: EntitySpec, cfg: RouteConfig) -> np.ndarray:
    """(N, 2) free cells from which ``entity`` is close and in plain sight."""
    cells = grid.free_cells()
    centre = np.array([entity.position[0], entity.position[2]])
    surface = np.hypot(cells[:, 0] - centre[0], cells[:, 1] - centre[1]) - entity.radius
    near = cells[(surface >= cfg.approach_min) & (surface <= cfg.approach_max)]
    if not len(near):
        return near
    # the whole landmark in sight from anywhere within ARRIVE distance of the point: rays from
    # the point shifted sideways by 0.2 m to the landmark's centre shifted by 0.8 radius
    d = near - centre
    side = np.stack([-d[:, 1], d[:, 0]], 1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    keep = np.ones(len(near), dtype=bool)
    for a in (-0.2, 0.0, 0.2):
        for b in (-0.8 * entity.radius, 0.0, 0.8 * entity.radius):
            src = near + a * side
            dst = centre + b * side
            keep &= grid.unobstructed(dst, src)
    return near[keep]


def best_approach(field: DistanceField, cells: np.ndarray) -> tuple[tuple[float, float], float] | None:
    """The approach cell nearest (geodesically) to where ``field`` was computed from."""
    if len(cells) == 0:
        return None
    ix, iz = field.grid.cells_of(cells)
    d = field.dist[ix, iz]
    j = int(np.argmin(d))
    if not np.isfinite(d[j]):
        return None
    return (float(cells[j, 0]), float(cells[j, 1])), float(d[j])


class RoutePlanner:
    """Samples routes in one house; caches what does not change between draws."""

    def __init__(self, spec: SceneSpec, grid: OccupancyGrid, cfg: RouteConfig = RouteConfig()) -> None:
        self.spec, self.grid, self.cfg = spec, grid, cfg
        self.landmarks = spec.landmarks()
        self.cells = grid.free_cells()
        self.cell_rooms = np.array([spec.room_at(x, z) for x, z in self.cells], dtype=object)
        self.approach = {e.entity_id: approach_cells(grid, e, cfg) for e in self.landmarks}
        self._to_goal: dict[int, np.ndarray] = {}  # landmark id -> geodesic distance of each free cell

    def _distance_to(self, entity_id: int) -> np.ndarray:
        """(F,) geodesic distance from each free cell to the landmark's approach region."""
        if entity_id not in self._to_goal:
            d = self.grid.distance_to_cells(self.approach[entity_id])
            self._to_goal[entity_id] = d[self.grid.cells_of(self.cells)]
        return self._to_goal[entity_id]

    def sample(self, rng: np.random.Generator, num_landmarks: int | None = None) -> Route | None:
        """One random route, or None when this draw does not satisfy the constraints."""
        return self.sample_with_reason(rng, num_landmarks)[0]

    def usable_landmarks(self) -> list[EntitySpec]:
        return [e for e in self.landmarks if len(self.approach[e.entity_id])]

    def shared_start(self, rng: np.random.Generator, n_goals: int) -> tuple[tuple[float, float], float, list[int]] | None:
        """A start pose for ``n_goals`` episodes with different goals (``GenerateConfig.shared_start``):
        a free cell from which at least ``n_goals`` landmarks lie within [min_length, max_length]
        (geodesic), a heading, and those landmarks' ids in a random order (episode m of the group
        takes its goal from ids m, m + n, ... so no two members share a goal); None if no cell fits."""
        cfg = self.cfg
        usable = self.usable_landmarks()
        if len(usable) < n_goals:
            return None
        dists = np.stack([self._distance_to(e.entity_id) for e in usable])  # (L, cells)
        in_range = (dists >= cfg.min_length) & (dists <= cfg.max_length)
        ok = in_range.sum(0) >= n_goals
        if not ok.any():
            return None
        cell = int(rng.choice(np.flatnonzero(ok)))
        goals = [usable[i].entity_id for i in np.flatnonzero(in_range[:, cell])]
        goals = [goals[int(i)] for i in rng.permutation(len(goals))]
        return tuple(map(float, self.cells[cell])), float(rng.uniform(-math.pi, math.pi)), goals

    def sample_with_reason(self, rng: np.random.Generator, num_landmarks: int | None = None,
                           start_pose: tuple[tuple[float, float], float] | None = None,
                           goal_ids: list[int] | None = None) -> tuple[Route | None, str]:
        """(route, "") or (None, why this draw was rejected). ``start_pose`` ((x, z), yaw) fixes the
        start and ``goal_ids`` the candidate goal landmarks (a shared-start group, ``shared_start``)."""
        spec, grid, cfg = self.spec, self.grid, self.cfg
        usable = self.usable_landmarks()
        usable_goals = usable if goal_ids is None else [e for e in usable if e.entity_id in set(goal_ids)]
        if not usable_goals:
            return None, "no_approachable_landmark"
        k = int(num_landmarks if num_landmarks is not None else rng.integers(cfg.min_landmarks, cfg.max_landmarks + 1))
        k = min(k, len(usable))
        goal_lm = usable_goals[int(rng.integers(len(usable_goals)))]
        goal_room = spec.room_at(goal_lm.position[0], goal_lm.position[2])
        if start_pose is not None:
            start, start_yaw = (float(start_pose[0][0]), float(start_pose[0][1])), float(start_pose[1])
        else:
            # starts far enough for k landmarks (about 2 m a landmark), preferably in another room
            dist = self._distance_to(goal_lm.entity_id)
            ok = (dist >= max(cfg.min_length, 2.0 * k)) & (dist <= cfg.max_length)
            if not ok.any():
                ok = (dist >= cfg.min_length) & (dist <= cfg.max_length)
            if rng.random() < cfg.other_room_prob and len(spec.rooms) > 1 and (ok & (self.cell_rooms != goal_room)).any():
                ok &= self.cell_rooms != goal_room
            pool = self.cells[ok]
            if len(pool) == 0:
                return None, "no_start_cell"
            start = tuple(map(float, pool[int(rng.integers(len(pool)))]))
            start_yaw = float(rng.uniform(-math.pi, math.pi))
        found = best_approach(grid.distance_field(*start), self.approach[goal_lm.entity_id])
        if found is None:
            return None, "goal_unreachable"
        goal_pt, direct = found
        if not cfg.min_length <= direct <= cfg.max_length:
            return None, "start_too_close" if direct < cfg.min_length else "start_too_far"
        direct_path = smooth_path(grid, grid.distance_field(*goal_pt).path_from(*start))

        # intermediate landmarks: near the direct path first (ordered by progress along it)
        others = [e for e in usable if e.entity_id != goal_lm.entity_id]
        progress, near = _progress_along(direct_path, others)
        total = polyline_length(direct_path)
        gap = cfg.min_leg + 0.5  # spacing along the path between consecutive landmarks
        on_way = [(e, p) for e, p, d in zip(others, progress, near)
                  if d - e.radius <= cfg.near_path and gap <= p <= total - gap]
        chosen: list[EntitySpec] = []
        if k > 1:
            picked: list[tuple[EntitySpec, float]] = []
            for i in rng.permutation(len(on_way)):
                e, p = on_way[int(i)]
                if len(picked) < k - 1 and all(abs(p - q) >= gap for _, q in picked):
                    picked.append((e, p))
            chosen = [e for e, _ in sorted(picked, key=lambda t: t[1])]
            if len(chosen) < k - 1:  # detours to landmarks off the path
                rest = [e for e in others if e not in chosen]
                extra = [rest[int(i)] for i in rng.permutation(len(rest))[: k - 1 - len(chosen)]]
                chosen = _nearest_neighbour_order(np.asarray(start), chosen + extra)
        order = chosen + [goal_lm]

        # legs through the approach points, each leg from where the previous one ended
        here = start
        subgoals, legs = [], []
        for e in order:
            found = best_approach(grid.distance_field(*here), self.approach[e.entity_id])
            if found is None:
                return None, "landmark_unreachable"
            pt, leg_length = found
            if leg_length < cfg.min_leg:
                return None, "leg_too_short"
            legs.append(smooth_path(grid, grid.distance_field(*pt).path_from(*here)))
            subgoals.append(pt)
            here = pt
        route = Route(spec.scene_id, start, start_yaw, tuple(e.entity_id for e in order), tuple(subgoals), tuple(legs), direct)
        if route.length > cfg.max_detour * direct + 3.0:
            return None, "detour_too_long"
        return route, ""


def _progress_along(path: np.ndarray, entities: list[EntitySpec]) -> tuple[list[float], list[float]]:
    """Arc length of each entity's closest point on ``path`` and its distance to the path."""
    seg_a, seg_b = path[:-1], path[1:]
    lengths = np.linalg.norm(seg_b - seg_a, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    progress, dist = [], []
    for e in entities:
        p = np.array([e.position[0], e.position[2]])
        ab = seg_b - seg_a
        t = np.clip(((p - seg_a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
        closest = seg_a + t[:, None] * ab
        d = np.linalg.norm(closest - p, axis=1)
        j = int(np.argmin(d))
        progress.append(float(cum[j] + t[j] * lengths[j]))
        dist.append(float(d[j]))
    return progress, dist


def _nearest_neighbour_order(start: np.ndarray, entities: list[EntitySpec]) -> list[EntitySpec]:
    out, here, left = [], np.asarray(start, dtype=float), list(entities)
    while left:
        j = int(np.argmin([math.hypot(e.position[0] - here[0], e.position[2] - here[1]) for e in left]))
        e = left.pop(j)
        out.append(e)
        here = np.array([e.position[0], e.position[2]])
    return out
