"""Seeded procedural houses: 2 to 5 rectangular rooms on a jittered grid, connected by
doorways, with varied textures and named landmark objects plus same-type distractors of other
colours (so "the red box" has to be grounded against "the blue box").

Pure numpy (no GL), so houses can be generated, validated and saved anywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, ClassVar

import numpy as np

from finevln.core.config import NonNegInt, PosInt, Range, Rule
from finevln.envs.miniworld.grid import OccupancyGrid, point_segment_distance, wall_segments
from finevln.datasets.scenes import CATEGORIES, CEIL_TEXTURES, COLORS, DEFAULT_WALL_HEIGHT, FLOOR_TEXTURES, WALL_TEXTURES, DoorwaySpec, EntitySpec, RoomSpec, SceneSpec, category_geometry, entity_name

_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@dataclass(frozen=True)
class HouseConfig:
    """How houses are drawn. Sizes in metres."""

    min_rooms: Annotated[int, Range(ge=1, hint="a house needs rooms")] = 2
    max_rooms: Annotated[int, Range(le=9, hint="a 3x3 grid")] = 5
    room_size_min: Annotated[float, Range(ge=2.5)] = 3.6
    room_size_max: float = 5.6
    door_width_min: Annotated[float, Range(ge=1.0, hint="agent radius 0.4 m")] = 1.2
    door_width_max: float = 1.6
    extra_door_prob: float = 0.25  # chance of each non-tree adjacency also getting a doorway
    min_landmarks: PosInt = 4  # named landmark objects per house (instruction candidates)
    max_landmarks: int = 10
    min_distractors: NonNegInt = 1  # same-category objects of another colour
    max_distractors: int = 3
    max_entities_per_room: PosInt = 4
    wall_height: Annotated[float, Range(ge=2.0, hint="camera at 1.5 m")] = DEFAULT_WALL_HEIGHT
    max_attempts: PosInt = 50

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("max_rooms", lambda c: c.max_rooms >= c.min_rooms, "({max_rooms}) must be >= min_rooms ({min_rooms})"),
        Rule("room_size_min", lambda c: c.room_size_min <= c.room_size_max,
             "must be <= room_size_max, got {room_size_min}, {room_size_max}"),
        Rule("door_width_min", lambda c: c.door_width_min <= c.door_width_max,
             "must be <= door_width_max, got {door_width_min}, {door_width_max}"),
        Rule("door_width_max", lambda c: c.door_width_max <= c.room_size_min - 0.8,
             "({door_width_max}) must leave 0.4 m of wall each side of a room_size_min ({room_size_min}) wall"),
        Rule("min_landmarks", lambda c: c.min_landmarks <= c.max_landmarks,
             "must be <= max_landmarks, got {min_landmarks}, {max_landmarks}"),
        Rule("min_distractors", lambda c: c.min_distractors <= c.max_distractors,
             "must be <= max_distractors, got {min_distractors}, {max_distractors}"),
        Rule("min_landmarks", lambda c: c.min_landmarks + c.min_distractors <= c.min_rooms * c.max_entities_per_room,
             lambda c: f"more landmarks than fit: min_landmarks + min_distractors = {c.min_landmarks + c.min_distractors} "
                       f"> min_rooms x max_entities_per_room = {c.min_rooms * c.max_entities_per_room}; lower the "
                       "counts or raise min_rooms / max_entities_per_room"),
        Rule("max_landmarks", lambda c: c.max_landmarks <= distinct_names(),
             "({max_landmarks}) exceeds the number of distinct names available"),
    )


def distinct_names() -> int:
    """Landmark names a house can tell apart: each plain category once, each coloured one per colour."""
    colored = sum(1 for c in CATEGORIES.values() if c["colored"])
    return len(CATEGORIES) - colored + colored * len(COLORS)


def generate_house(scene_id: str, seed: int, cfg: HouseConfig = HouseConfig()) -> SceneSpec:
    """A house with connected free space and every entity reachable; retries with the seed's
    RNG until one passes (raises after ``cfg.max_attempts``)."""
    rng = np.random.default_rng(seed)
    for attempt in range(cfg.max_attempts):
        rooms, doors = _layout(rng, cfg)
        spec = SceneSpec(scene_id, rooms, doors, (), cfg.wall_height, seed)
        entities = _place_entities(rng, spec, cfg)
        if entities is None:
            continue
        spec = SceneSpec(scene_id, rooms, doors, entities, cfg.wall_height, seed, {"attempts": attempt + 1})
        if _connected(spec):
            return spec
    raise RuntimeError(f"house {scene_id} (seed {seed}): no valid layout in {cfg.max_attempts} attempts; relax the house config")


def _layout(rng: np.random.Generator, cfg: HouseConfig) -> tuple[tuple[RoomSpec, ...], tuple[DoorwaySpec, ...]]:
    n = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
    # grow a random polyomino of n cells on a 3x3 grid
    cells = [(int(rng.integers(0, 3)), int(rng.integers(0, 3)))]
    while len(cells) < n:
        frontier = sorted({(c[0] + dx, c[1] + dz) for c in cells for dx, dz in _NEIGHBOURS
                           if 0 <= c[0] + dx < 3 and 0 <= c[1] + dz < 3} - set(cells))
        cells.append(frontier[int(rng.integers(len(frontier)))])
    widths = rng.uniform(cfg.room_size_min, cfg.room_size_max, size=3)
    depths = rng.uniform(cfg.room_size_min, cfg.room_size_max, size=3)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    zs = np.concatenate([[0.0], np.cumsum(depths)])
    walls = rng.permutation(len(WALL_TEXTURES))
    rooms = []
    for i, (cx, cz) in enumerate(cells):
        floor = FLOOR_TEXTURES[int(rng.integers(len(FLOOR_TEXTURES)))]
        wall = WALL_TEXTURES[int(walls[i % len(walls)])]
        ceil = CEIL_TEXTURES[int(rng.integers(len(CEIL_TEXTURES)))]
        rooms.append(RoomSpec(i, round(float(xs[cx]), 3), round(float(xs[cx + 1]), 3), round(float(zs[cz]), 3),
                              round(float(zs[cz + 1]), 3), wall, floor, ceil))
    index = {c: i for i, c in enumerate(cells)}
    adj = sorted({tuple(sorted((index[c], index[(c[0] + dx, c[1] + dz)]))) for c in cells
                  for dx, dz in _NEIGHBOURS if (c[0] + dx, c[1] + dz) in index})
    # random spanning tree (Kruskal on shuffled edges) plus a few extra doorways
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    doors = []
    for k in rng.permutation(len(adj)):
        a, b = adj[int(k)]
        tree_edge = find(a) != find(b)
        if tree_edge:
            parent[find(a)] = find(b)
        if tree_edge or rng.random() < cfg.extra_door_prob:
            doors.append(_doorway(rng, cfg, rooms[a], rooms[b]))
    return tuple(rooms), tuple(doors)


def _doorway(rng: np.random.Generator, cfg: HouseConfig, ra: RoomSpec, rb: RoomSpec) -> DoorwaySpec:
    if abs(ra.max_x - rb.min_x) < 1e-6 or abs(rb.max_x - ra.min_x) < 1e-6:  # side by side in x
        axis, at = "z", (ra.max_x if abs(ra.max_x - rb.min_x) < 1e-6 else ra.min_x)
        lo, hi = max(ra.min_z, rb.min_z), min(ra.max_z, rb.max_z)
    else:
        axis, at = "x", (ra.max_z if abs(ra.max_z - rb.min_z) < 1e-6 else ra.min_z)
        lo, hi = max(ra.min_x, rb.min_x), min(ra.max_x, rb.max_x)
    width = float(rng.uniform(cfg.door_width_min, cfg.door_width_max))
    start = float(rng.uniform(lo + 0.4, hi - 0.4 - width))
    return DoorwaySpec(ra.room_id, rb.room_id, axis, round(start, 3), round(start + width, 3), round(at, 3))


def _place_entities(rng: np.random.Generator, spec: SceneSpec, cfg: HouseConfig) -> tuple[EntitySpec, ...] | None:
    n_rooms = len(spec.rooms)
    capacity = n_rooms * cfg.max_entities_per_room
    n_distract = int(rng.integers(cfg.min_distractors, cfg.max_distractors + 1))
    n_land = int(rng.integers(cfg.min_landmarks, cfg.max_landmarks + 1))
    n_land = max(1, min(n_land, capacity - n_distract))
    n_distract = min(n_distract, capacity - n_land)
    # distinct names: each plain category at most once, coloured ones once per colour
    names: list[tuple[str, str | None]] = []
    for cat, info in CATEGORIES.items():
        if info["colored"]:
            names += [(cat, c) for c in COLORS]
        else:
            names.append((cat, None))
    order = rng.permutation(len(names))
    chosen = [names[int(i)] for i in order[:n_land]]
    # make sure coloured categories appear, so distractors of another colour exist
    colored = [i for i, (c, col) in enumerate(chosen) if col is not None]
    if n_distract and not colored:
        chosen[-1] = (("box", "ball")[int(rng.integers(2))], COLORS[int(rng.integers(len(COLORS)))])
        colored = [len(chosen) - 1]
    used = set(chosen)
    distract: list[tuple[str, str | None]] = []
    for _ in range(n_distract):
        cat = chosen[colored[int(rng.integers(len(colored)))]][0]
        free_colors = [c for c in COLORS if (cat, c) not in used]
        if not free_colors:
            continue
        pick = (cat, free_colors[int(rng.integers(len(free_colors)))])
        used.add(pick)
        distract.append(pick)
    items = [(c, col, "landmark") for c, col in chosen] + [(c, col, "distractor") for c, col in distract]

    segs = wall_segments(spec)
    door_centres = np.array([d.center for d in spec.doorways]).reshape(-1, 2)
    per_room = [0] * n_rooms
    placed: list[EntitySpec] = []
    for eid, (cat, color, role) in enumerate(items):
        size, radius = category_geometry(cat)
        for _try in range(60):
            rooms_ok = [r for r in spec.rooms if per_room[r.room_id] < cfg.max_entities_per_room]
            if not rooms_ok:
                return None
            room = rooms_ok[int(rng.integers(len(rooms_ok)))]
            m = radius + 0.15
            if room.max_x - room.min_x <= 2 * m or room.max_z - room.min_z <= 2 * m:
                continue
            x = float(rng.uniform(room.min_x + m, room.max_x - m))
            z = float(rng.uniform(room.min_z + m, room.max_z - m))
            p = np.array([[x, z]])
            if point_segment_distance(p, segs)[0] < m:
                continue
            if len(door_centres) and np.hypot(*(door_centres - p).T).min() < radius + 1.3:
                continue  # keep doorways clear
            # leave room for the agent (diameter 0.8 m) to pass between objects
            if any(math.hypot(x - e.position[0], z - e.position[2]) < radius + e.radius + 1.0 for e in placed):
                continue
            yaw = float(rng.uniform(-math.pi, math.pi))
            placed.append(EntitySpec(eid, entity_name(cat, color), cat, color, (round(x, 3), 0.0, round(z, 3)),
                                     tuple(round(s, 3) for s in size), round(yaw, 4), round(radius, 4), role))
            per_room[room.room_id] += 1
            break
        else:
            return None
    return tuple(placed)


def _connected(spec: SceneSpec) -> bool:
    """All free space is one component, every room has free space, and every entity can be
    approached to within 1.5 m of its surface."""
    grid = OccupancyGrid.build(spec)
    free = grid.free_cells()
    if len(free) == 0:
        return False
    field = grid.distance_field(*free[0])
    reach = np.isfinite(field.dist) & grid.free
    if reach.sum() != grid.free.sum():
        return False
    cells = free
    for r in spec.rooms:
        if not np.any((cells[:, 0] > r.min_x) & (cells[:, 0] < r.max_x) & (cells[:, 1] > r.min_z) & (cells[:, 1] < r.max_z)):
            return False
    for e in spec.entities:
        d = np.hypot(cells[:, 0] - e.position[0], cells[:, 1] - e.position[2]) - e.radius
        if not np.any(d < 1.5):
            return False
    return True
