"""The embedded benchmark's ``NavEnv``: MiniWorld houses built from scene specs.

One renderer per process is MiniWorld's rule (all worlds share display list 1); this env
recompiles the static display list whenever another env of the same process rendered last,
so several envs in one process stay correct, only slower when they alternate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np

from finevln.core.config import PosFloat, PosInt, Range, from_dict
from finevln.core.episodes import Episode
from finevln.core.actions import FORWARD_STEP_M, TURN_STEP_DEG, Action, Observation
from finevln.envs.base import EpisodeSteps
from finevln.envs.miniworld.grid import DistanceField, OccupancyGrid
from finevln.envs.miniworld.render_ids import IdRenderer, boxes_from_ids, import_miniworld, quiet
from finevln.datasets.scenes import CATEGORIES, RoomSpec, SceneSpec, load_scene

CAMERA_HEIGHT = 1.5  # MiniWorld's agent camera, metres
CAMERA_FOV_Y_DEG = 60.0
_STATIC_OWNER: list[Any] = [None]  # the world whose static scene is in display list 1


@dataclass(frozen=True)
class EnvConfig:
    width: PosInt = 96
    height: PosInt = 96
    max_steps: PosInt = 500  # VLN-CE's limit
    forward_step_m: PosFloat = FORWARD_STEP_M
    turn_step_deg: PosFloat = TURN_STEP_DEG
    # an entity counts as visible when at least max(3, fraction * W * H) of its pixels survive
    # the depth test (5 pixels at 96 x 96)
    min_visible_fraction: Annotated[float, Range(ge=0, lt=1)] = 5e-4

    @property
    def min_visible_pixels(self) -> int:
        return max(3, int(math.ceil(self.min_visible_fraction * self.width * self.height)))


@dataclass(frozen=True)
class EnvState:
    """Everything that changes during an episode (entities are static in these houses)."""

    scene_id: str
    episode_id: str | None
    position: tuple[float, float, float]
    yaw: float
    step: int
    done: bool
    stopped: bool


def camera_intrinsics(width: int, height: int, fov_y_deg: float = CAMERA_FOV_Y_DEG) -> np.ndarray:
    """Pinhole K of MiniWorld's gluPerspective camera (square pixels, centred principal point)."""
    fy = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
    return np.array([[fy, 0.0, width / 2.0], [0.0, fy, height / 2.0], [0.0, 0.0, 1.0]])


def camera_pose(position: np.ndarray, yaw: float, height: float = CAMERA_HEIGHT) -> np.ndarray:
    """4x4 camera-to-world, OpenCV axes: x right, y down, z forward = (cos yaw, 0, -sin yaw)."""
    pose = np.eye(4)
    pose[:3, 0] = (math.sin(yaw), 0.0, math.cos(yaw))
    pose[:3, 1] = (0.0, -1.0, 0.0)
    pose[:3, 2] = (math.cos(yaw), 0.0, -math.sin(yaw))
    pose[:3, 3] = (position[0], position[1] + height, position[2])
    return pose


def wrap_angle(a: float) -> float:
    return math.remainder(a, 2.0 * math.pi)


def _sphere_mesh(slices: int = 18, stacks: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Unit-diameter UV sphere resting on y = 0: (T, 3, 3) triangle vertices and normals."""
    tris, norms = [], []
    for i in range(stacks):
        t0, t1 = math.pi * i / stacks, math.pi * (i + 1) / stacks
        for j in range(slices):
            p0, p1 = 2 * math.pi * j / slices, 2 * math.pi * (j + 1) / slices
            q = [np.array([math.sin(t) * math.cos(p), math.cos(t), math.sin(t) * math.sin(p)]) for t, p in
                 ((t0, p0), (t1, p0), (t1, p1), (t0, p1))]
            for tri in ((q[0], q[2], q[1]), (q[0], q[3], q[2])):
                tris.append([v * 0.5 + np.array([0.0, 0.5, 0.0]) for v in tri])
                norms.append(list(tri))
    return np.asarray(tris), np.asarray(norms)


def _build_entity(mw_entity: Any, spec_entity: Any) -> Any:
    """A MiniWorld entity for a spec entity, marked static so that it is drawn from the
    static display list (nothing moves in these houses). Balls are a 432-triangle sphere of
    MiniWorld's colour instead of its 5192-triangle mesh, which cost ~1 ms a frame each."""
    from pyglet import gl

    info = CATEGORIES[spec_entity.category]
    if spec_entity.category == "box":

        class _StaticBox(mw_entity.Box):
            is_static = True

        ent = _StaticBox(color=spec_entity.color, size=list(spec_entity.size))
    elif spec_entity.category == "ball":
        tris, norms = _sphere_mesh()
        size = float(spec_entity.size[1])

        class _Ball(mw_entity.Entity):
            is_static = True

            def render(self) -> None:
                gl.glDisable(gl.GL_TEXTURE_2D)
                gl.glColor3f(*mw_entity.COLORS[spec_entity.color])
                gl.glPushMatrix()
                gl.glTranslatef(*self.pos)
                gl.glScalef(size, size, size)
                gl.glBegin(gl.GL_TRIANGLES)
                for tri, nrm in zip(tris, norms):
                    for v, n in zip(tri, nrm):
                        gl.glNormal3f(*n)
                        gl.glVertex3f(*v)
                gl.glEnd()
                gl.glPopMatrix()

        ent = _Ball()
        ent.height = size
    else:
        ent = mw_entity.MeshEnt(mesh_name=info["mesh"], height=spec_entity.size[1], static=True)
    ent.radius = float(spec_entity.radius)  # collision disc as in the spec (and the grid)
    return ent


class MiniWorldNavEnv(EpisodeSteps):
    """``NavEnv`` over embedded houses. ``reset(episode)`` builds the episode's house from its
    spec (from ``data_root/scenes`` or a spec passed in) when the scene changes."""

    def __init__(self, config: EnvConfig = EnvConfig(), data_root: str | Path | None = None) -> None:
        self.config = config
        self.data_root = Path(data_root) if data_root is not None else None
        mw = import_miniworld()
        import miniworld.entity as mw_entity

        self._mw_entity = mw_entity
        env = self

        class _House(mw.MiniWorldEnv):
            def _gen_world(self) -> None:
                env._gen_world(self)

        self._spec: SceneSpec = SceneSpec("empty", (RoomSpec(0, 0.0, 4.0, 0.0, 4.0),), (), ())
        self._start: tuple[np.ndarray, float] = (np.array([2.0, 0.0, 2.0]), 0.0)
        with quiet():
            self.world = _House(obs_width=config.width, obs_height=config.height, window_width=16,
                                window_height=16, max_episode_steps=config.max_steps)
            self._ids = IdRenderer(config.width, config.height)
            self._ids.compile(self.world, [])
        _STATIC_OWNER[0] = self.world
        self._entities: list[Any] = []  # MiniWorld entities in sorted entity-id order
        self._entity_ids = np.zeros(0, dtype=np.int64)
        self._scenes: dict[str, SceneSpec] = {}
        self._grids: dict[tuple[str, float], OccupancyGrid] = {}
        self._goal_field: DistanceField | None = None
        self._fields: dict[tuple[float, float], DistanceField] = {}  # goal -> field, current house
        self.episode: Episode | None = None
        self.intrinsics = camera_intrinsics(config.width, config.height, self.world.agent.cam_fov_y)
        self._set_steps()

    # --- scenes ---------------------------------------------------------------------------

    @classmethod
    def from_data_root(cls, data_root: str | Path | None = None, width: int = 96, height: int = 96,
                       **kwargs: Any) -> "MiniWorldNavEnv":
        """An env that loads scenes from ``<data_root>/scenes`` as episodes ask for them."""
        return cls(from_dict(EnvConfig, {"width": width, "height": height, **kwargs}, "env"), data_root=data_root)

    def _gen_world(self, world: Any) -> None:
        spec = self._spec
        for r in spec.rooms:
            world.add_rect_room(r.min_x, r.max_x, r.min_z, r.max_z, wall_tex=r.wall_tex, floor_tex=r.floor_tex,
                                ceil_tex=r.ceil_tex, wall_height=spec.wall_height)
        for d in spec.doorways:
            a, b = world.rooms[d.room_a], world.rooms[d.room_b]
            if d.axis == "x":
                world.connect_rooms(a, b, min_x=d.lo, max_x=d.hi)
            else:
                world.connect_rooms(a, b, min_z=d.lo, max_z=d.hi)
        self._entities = []
        for e in sorted(spec.entities, key=lambda e: e.entity_id):
            ent = _build_entity(self._mw_entity, e)
            world.place_entity(ent, pos=np.array(e.position, dtype=np.float64), dir=e.yaw)
            self._entities.append(ent)
        pos, yaw = self._start
        world.place_agent(pos=np.array(pos, dtype=np.float64), dir=float(yaw))

    def scene(self, scene_id: str) -> SceneSpec:
        if scene_id not in self._scenes:
            if self.data_root is None:
                raise ValueError(f"scene {scene_id!r} is not loaded and the env has no data_root; pass scene= to reset")
            self._scenes[scene_id] = load_scene(self.data_root, scene_id)
        return self._scenes[scene_id]

    def load_scene(self, spec: SceneSpec) -> None:
        """Build ``spec`` into the renderer (no-op when it is already built)."""
        self._scenes[spec.scene_id] = spec
        if spec is self._spec or (spec.scene_id == self._spec.scene_id and spec == self._spec):
            return
        self._spec = spec
        self._grids.clear()  # grids (with their graphs, MBs each) only for the current house
        self._fields.clear()
        with quiet():
            self.world.reset()
            self._ids.compile(self.world, self._entities)
        _STATIC_OWNER[0] = self.world
        self._entity_ids = np.asarray([e.entity_id for e in sorted(spec.entities, key=lambda e: e.entity_id)], dtype=np.int64)

    @property
    def spec(self) -> SceneSpec:
        return self._spec

    def grid(self, margin: float = 0.0) -> OccupancyGrid:
        """The current scene's occupancy grid (margin 0 = MiniWorld's exact collision disc)."""
        key = (self._spec.scene_id, margin)
        if key not in self._grids:
            self._grids[key] = OccupancyGrid.build(self._spec, margin=margin)
        return self._grids[key]

    # --- episode control ------------------------------------------------------------------
    def reset(self, episode: Episode, scene: SceneSpec | None = None) -> Observation:
        self.load_scene(scene if scene is not None else self.scene(episode.scene_id))
        self.episode = episode
        goal = (float(episode.goal_position[0]), float(episode.goal_position[2]))
        if goal not in self._fields:
            self._fields[goal] = self.grid().distance_field(*goal)
        self._goal_field = self._fields[goal]
        return self.set_pose(np.asarray(episode.start_position, dtype=np.float64), episode.start_yaw)

    def set_pose(self, position: np.ndarray, yaw: float, step: int = 0) -> Observation:
        """Put the agent anywhere (no collision check) and start counting steps from ``step``."""
        self.world.agent.pos = np.array([position[0], 0.0, position[2]], dtype=np.float64)
        self.world.agent.dir = wrap_angle(float(yaw))
        self._set_steps(step)
        return self._observation()

    def _where(self) -> str:
        return str(self.episode.episode_id) if self.episode is not None else self._spec.scene_id

    def step(self, action: int) -> Observation:
        self._check_running()
        a = Action(int(action))
        turn = math.radians(self.config.turn_step_deg)
        if a == Action.STOP:
            self._stopped = True
        elif a == Action.MOVE_FORWARD:
            self._forward(self.config.forward_step_m)
        elif a == Action.TURN_LEFT:
            self.world.agent.dir = wrap_angle(self.world.agent.dir + turn)
        else:
            self.world.agent.dir = wrap_angle(self.world.agent.dir - turn)
        return self._advance()

    def move(self, forward_m: float, turn_rad: float) -> Observation:
        """Turn by ``turn_rad`` (positive = left), then move ``forward_m`` (sliding along walls
        on contact, like FORWARD). A long move is made in sub-steps of at most one FORWARD step,
        each collision-checked: checking only the end point let a 1 m move jump through a wall
        (the contract test in tests/contracts found it); a move of one FORWARD step or less is one
        sub-step, as before."""
        self._check_running()
        self.world.agent.dir = wrap_angle(self.world.agent.dir + float(turn_rad))
        forward_m = float(forward_m)
        parts = max(1, math.ceil(abs(forward_m) / self.config.forward_step_m - 1e-9))
        for _ in range(parts):
            self._forward(forward_m / parts)
        return self._advance()

    def stop(self) -> Observation:
        return self.step(Action.STOP)

    def _free(self, pos: np.ndarray) -> bool:
        agent = self.world.agent
        return not self.world.intersect(agent, pos, agent.radius)

    def _forward(self, dist: float) -> bool:
        """Move ``dist`` along the heading with sliding, as Habitat's VLN-CE configs do: on
        contact the agent goes as far as it can (bisection, deterministic), then slides the
        rest along the axis-aligned wall (the free component of the remaining motion).
        Returns whether the full motion was possible."""
        agent = self.world.agent
        move = agent.dir_vec * dist
        start = agent.pos.copy()
        if dist == 0.0 or self._free(start + move):
            agent.pos = start + move
            return True
        lo, hi = 0.0, 1.0
        for _ in range(12):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if self._free(start + move * mid) else (lo, mid)
        pos = start + move * lo
        rest = move * (1.0 - lo)
        # slide: the larger free axis component of what is left
        for axis in sorted((0, 2), key=lambda a: -abs(rest[a])):
            part = np.zeros(3)
            part[axis] = rest[axis]
            if abs(part[axis]) < 1e-9:
                continue
            a, b = 0.0, 1.0
            if self._free(pos + part):
                a = 1.0
            else:
                for _ in range(12):
                    mid = (a + b) / 2
                    a, b = (mid, b) if self._free(pos + part * mid) else (a, mid)
            if a > 0:
                pos = pos + part * a
                break
        agent.pos = pos
        return False

    @property
    def position(self) -> np.ndarray:
        return self.world.agent.pos.copy()

    @property
    def yaw(self) -> float:
        return float(self.world.agent.dir)

    def entity_names(self) -> dict[int, str]:
        """{entity id: name} of the current scene's named entities (what a detector is asked for)."""
        return {int(e.entity_id): str(e.name) for e in self.spec.entities}

    def geodesic_distance(self, position: np.ndarray | None = None) -> float:
        if self._goal_field is None:
            raise RuntimeError("geodesic_distance needs an episode: call reset(episode) first")
        p = self.world.agent.pos if position is None else np.asarray(position)
        return self._goal_field(float(p[0]), float(p[2]))

    # --- state ----------------------------------------------------------------------------
    def snapshot(self) -> EnvState:
        p = self.world.agent.pos
        return EnvState(self._spec.scene_id, self.episode.episode_id if self.episode else None,
                        (float(p[0]), float(p[1]), float(p[2])), float(self.world.agent.dir),
                        self._step, self._done, self._stopped)

    def restore(self, state: EnvState) -> Observation:
        if state.scene_id != self._spec.scene_id:
            self.load_scene(self.scene(state.scene_id))
        self.world.agent.pos = np.array(state.position, dtype=np.float64)
        self.world.agent.dir = state.yaw
        self._set_steps(state.step, state.done, state.stopped)
        return self._observation()

    # --- rendering ------------------------------------------------------------------------
    def _ensure_static(self) -> None:
        if _STATIC_OWNER[0] is not self.world:
            self.world._render_static()
            _STATIC_OWNER[0] = self.world

    def render_ids(self) -> np.ndarray:
        """(H, W) id map (render_ids.ID_*; entity k of the sorted entity list is ID_ENTITY0 + k)."""
        return self._ids.render(self.world)

    def observe(self) -> Observation:
        self._ensure_static()
        rgb = self.world.render_obs()
        depth = self.world.obs_fb.get_depth_map(0.04, 100.0)[..., 0]
        ids = self.render_ids()
        boxes, visible, _ = boxes_from_ids(ids, len(self._entities), self.config.min_visible_pixels)
        pos = self.world.agent.pos.astype(np.float64).copy()
        yaw = float(self.world.agent.dir)
        return Observation(
            rgb=rgb.copy(),
            depth=np.ascontiguousarray(depth, dtype=np.float32),
            pose=camera_pose(pos, yaw, self.world.agent.cam_height),
            intrinsics=self.intrinsics.copy(),
            position=pos,
            yaw=yaw,
            boxes=boxes,
            visible=visible,
            entity_ids=self._entity_ids.copy(),
            step=self._step,
        )

    def close(self) -> None:
        if _STATIC_OWNER[0] is self.world:
            _STATIC_OWNER[0] = None
        self.world.close()
