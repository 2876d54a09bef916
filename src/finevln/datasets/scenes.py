"""Scene (house) specs: the JSON that fully describes one embedded house, so any process can
rebuild it (evaluation, counterfactual rollouts, random views for the vision tower).

A spec is ``<data_root>/scenes/<scene_id>.json``::

    {"format": "finevln-scene/1", "scene_id": "house0003", "seed": 17, "wall_height": 2.74,
     "rooms": [{"room_id": 0, "min_x": 0, "max_x": 4.5, "min_z": 0, "max_z": 5.0,
                "wall_tex": "brick_wall", "floor_tex": "wood_planks", "ceil_tex": "ceiling_tiles"}],
     "doorways": [{"room_a": 0, "room_b": 1, "axis": "x", "lo": 1.2, "hi": 2.6}],
     "entities": [{"entity_id": 0, "name": "red box", "category": "box", "color": "red",
                   "position": [x, 0, z], "size": [sx, sy, sz], "yaw": 0.3, "role": "landmark"}]}

Rooms are axis-aligned rectangles whose walls touch; a doorway is an opening in the shared
wall, spanning ``[lo, hi]`` along ``axis`` ("x": the rooms are stacked in z and the opening
runs along x; "z": side by side in x, opening along z).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from finevln.core.episodes import Entity
from finevln.core.io import atomic_write_json, read_json

SCENE_FORMAT = "finevln-scene/1"

# What a person calls each category; "{color}" is filled for coloured categories.
# mesh: MiniWorld mesh name (None = MiniWorld primitive), height: metres.
CATEGORIES: dict[str, dict[str, Any]] = {
    "box": {"name": "{color} box", "mesh": None, "colored": True, "height": 0.6},
    "ball": {"name": "{color} ball", "mesh": None, "colored": True, "height": 0.55},
    "barrel": {"name": "barrel", "mesh": "barrel", "colored": False, "height": 0.95},
    "cone": {"name": "traffic cone", "mesh": "cone", "colored": False, "height": 0.7},
    "duckie": {"name": "rubber duck", "mesh": "duckie", "colored": False, "height": 0.55},
    "medkit": {"name": "first-aid kit", "mesh": "medkit", "colored": False, "height": 0.5},
    "office_chair": {"name": "office chair", "mesh": "office_chair", "colored": False, "height": 1.1},
    "office_desk": {"name": "desk", "mesh": "office_desk", "colored": False, "height": 0.8},
    "plant": {"name": "plant", "mesh": "tree_pine", "colored": False, "height": 1.3},
}
COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
WALL_TEXTURES = ("brick_wall", "drywall", "stucco", "concrete", "cinder_blocks", "wood", "marble", "white")
# (MiniWorld looks textures up as <name>_1.png ...; all names above exist in miniworld 2.1.0)
FLOOR_TEXTURES = ("wood_planks", "floor_tiles_bw", "concrete_tiles", "marble", "wood", "concrete", "asphalt")
CEIL_TEXTURES = ("ceiling_tiles", "ceiling_tile_noborder", "concrete_tiles", "white")
DEFAULT_WALL_HEIGHT = 2.74


def miniworld_data_dir() -> Path:
    """MiniWorld's package directory, found without importing it (importing needs GL)."""
    import importlib.util

    found = importlib.util.find_spec("miniworld")
    if found is None or not found.submodule_search_locations:
        raise ModuleNotFoundError("miniworld is not installed (pip install miniworld==2.1.0)")
    return Path(list(found.submodule_search_locations)[0])


@lru_cache(maxsize=None)
def mesh_extent(mesh_name: str) -> tuple[float, float, float]:
    """(sx, sy, sz) of a MiniWorld mesh in its own units, centred the way ``ObjMesh`` does
    (parsed from the .obj vertices, so no GL context is needed)."""
    path = miniworld_data_dir() / "meshes" / f"{mesh_name}.obj"
    if not path.exists():
        raise FileNotFoundError(f"{path}: MiniWorld mesh {mesh_name!r} not found")
    verts = [list(map(float, ln.split()[1:4])) for ln in path.read_text().splitlines() if ln.startswith("v ")]
    v = np.asarray(verts)
    lo, hi = v.min(0), v.max(0)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(hi[2] - lo[2])


def category_geometry(category: str, height: float | None = None) -> tuple[tuple[float, float, float], float]:
    """Extent (sx, sy, sz) and collision radius (MiniWorld's bounding cylinder) of a category."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown entity category {category!r}; known: {', '.join(CATEGORIES)}")
    info = CATEGORIES[category]
    h = float(height if height is not None else info["height"])
    if category == "box":
        return (h, h, h), math.sqrt(2.0) * h / 2.0
    if category == "ball":  # a sphere of diameter h
        return (h, h, h), h / 2.0
    sx, sy, sz = mesh_extent(info["mesh"])
    scale = h / sy
    # MiniWorld: radius = |max_coords.xz| * scale with max_coords the half-extents after centring.
    radius = math.hypot(sx / 2, sz / 2) * scale
    return (sx * scale, h, sz * scale), radius


def entity_name(category: str, color: str | None) -> str:
    info = CATEGORIES[category]
    return info["name"].format(color=color) if info["colored"] else info["name"]


@dataclass(frozen=True)
class RoomSpec:
    room_id: int
    min_x: float
    max_x: float
    min_z: float
    max_z: float
    wall_tex: str = "drywall"
    floor_tex: str = "wood_planks"
    ceil_tex: str = "ceiling_tiles"

    def contains(self, x: float, z: float, margin: float = 0.0) -> bool:
        return (self.min_x + margin <= x <= self.max_x - margin) and (self.min_z + margin <= z <= self.max_z - margin)

    @property
    def center(self) -> tuple[float, float]:
        return (self.min_x + self.max_x) / 2, (self.min_z + self.max_z) / 2


@dataclass(frozen=True)
class DoorwaySpec:
    room_a: int
    room_b: int
    axis: str  # "x" or "z": the coordinate the opening spans
    lo: float
    hi: float
    at: float  # the other coordinate: where the shared wall is

    @property
    def center(self) -> tuple[float, float]:
        mid = (self.lo + self.hi) / 2
        return (mid, self.at) if self.axis == "x" else (self.at, mid)

    @property
    def width(self) -> float:
        return self.hi - self.lo


@dataclass(frozen=True)
class EntitySpec:
    entity_id: int
    name: str
    category: str
    color: str | None
    position: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    radius: float
    role: str = "landmark"  # "landmark" (may be named by instructions) or "distractor"

    def to_entity(self) -> Entity:
        return Entity(self.entity_id, self.name, self.category, self.color, self.position, self.size)


@dataclass(frozen=True)
class SceneSpec:
    scene_id: str
    rooms: tuple[RoomSpec, ...]
    doorways: tuple[DoorwaySpec, ...]
    entities: tuple[EntitySpec, ...]
    wall_height: float = DEFAULT_WALL_HEIGHT
    seed: int | None = None
    meta: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        where = f"scene {self.scene_id}"
        if not self.rooms:
            raise ValueError(f"{where}: no rooms")
        ids = [r.room_id for r in self.rooms]
        if ids != list(range(len(ids))):
            raise ValueError(f"{where}: room ids must be 0..{len(ids) - 1} in order, got {ids}")
        for d in self.doorways:
            if d.axis not in ("x", "z"):
                raise ValueError(f"{where}: doorway axis must be 'x' or 'z', got {d.axis!r}")
            if not (0 <= d.room_a < len(ids) and 0 <= d.room_b < len(ids)):
                raise ValueError(f"{where}: doorway connects unknown rooms {d.room_a}, {d.room_b}")
            if d.hi <= d.lo:
                raise ValueError(f"{where}: doorway between rooms {d.room_a} and {d.room_b} has hi <= lo")
        eids = [e.entity_id for e in self.entities]
        if len(set(eids)) != len(eids):
            raise ValueError(f"{where}: duplicate entity ids {eids}")
        for e in self.entities:
            if e.category not in CATEGORIES:
                raise ValueError(f"{where}: entity {e.entity_id} has unknown category {e.category!r}; known: {', '.join(CATEGORIES)}")

    # --- queries --------------------------------------------------------------------------
    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(min_x, max_x, min_z, max_z) of the whole floor plan."""
        return (
            min(r.min_x for r in self.rooms),
            max(r.max_x for r in self.rooms),
            min(r.min_z for r in self.rooms),
            max(r.max_z for r in self.rooms),
        )

    def room_at(self, x: float, z: float) -> int | None:
        """Room id containing (x, z); None outside (points on a shared wall go to the first)."""
        for r in self.rooms:
            if r.contains(x, z):
                return r.room_id
        return None

    def entity(self, entity_id: int) -> EntitySpec:
        for e in self.entities:
            if e.entity_id == entity_id:
                return e
        raise KeyError(f"scene {self.scene_id}: no entity with id {entity_id}")

    def landmarks(self) -> list[EntitySpec]:
        return [e for e in self.entities if e.role == "landmark"]

    def entity_ids(self) -> np.ndarray:
        return np.asarray(sorted(e.entity_id for e in self.entities), dtype=np.int64)

    # --- JSON -----------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "format": SCENE_FORMAT,
            "scene_id": self.scene_id,
            "seed": self.seed,
            "wall_height": self.wall_height,
            "rooms": [vars(r) | {} for r in self.rooms],
            "doorways": [vars(d) | {} for d in self.doorways],
            "entities": [
                vars(e) | {"position": list(e.position), "size": list(e.size)} for e in self.entities
            ],
            "meta": dict(self.meta),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any], where: str = "scene") -> "SceneSpec":
        try:
            if data.get("format") != SCENE_FORMAT:
                raise ValueError(f"format is {data.get('format')!r}, expected {SCENE_FORMAT!r}")
            rooms = tuple(RoomSpec(**r) for r in data["rooms"])
            doors = tuple(DoorwaySpec(**d) for d in data["doorways"])
            ents = tuple(
                EntitySpec(**(e | {"position": tuple(map(float, e["position"])), "size": tuple(map(float, e["size"]))}))
                for e in data["entities"]
            )
            return cls(
                scene_id=str(data["scene_id"]),
                rooms=rooms,
                doorways=doors,
                entities=ents,
                wall_height=float(data.get("wall_height", DEFAULT_WALL_HEIGHT)),
                seed=data.get("seed"),
                meta=dict(data.get("meta", {})),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{where}: not a valid scene spec ({type(e).__name__}: {e})") from e


def scene_path(data_root: str | Path, scene_id: str) -> Path:
    return Path(data_root) / "scenes" / f"{scene_id}.json"


def save_scene(data_root: str | Path, spec: SceneSpec) -> Path:
    path = scene_path(data_root, spec.scene_id)
    atomic_write_json(path, spec.to_json())
    return path


def load_scene(data_root: str | Path, scene_id: str) -> SceneSpec:
    path = scene_path(data_root, scene_id)
    if not path.exists():
        raise FileNotFoundError(f"{path}: scene {scene_id!r} does not exist under {data_root}")
    return SceneSpec.from_json(read_json(path), where=str(path))
