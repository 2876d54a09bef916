"""``NavEnv`` over habitat-sim 0.3.x for R2R-CE and RxR-CE (not run on this project's
machines: habitat-sim has no Linux wheel on PyPI; every pure part is tested, see
tests/envs/test_habitat_*.py).

One ``habitat_sim.Simulator`` per env, reconfigured when an episode's scene differs. The agent
has VLN-CE's action space (``move_forward`` / ``turn_left`` / ``turn_right`` with the task's
step sizes) and three pinhole sensors at the task's camera height: ``rgb`` (COLOR), ``depth``
(DEPTH: metric z-depth, clipped to the task's range as habitat-lab does) and, for landmark
boxes, ``semantic`` (instance ids). Geodesic distances come from the navmesh through
``pathfinder.find_path(ShortestPath)``; the expert is habitat-sim's
``nav.GreedyGeodesicFollower`` (what habitat-lab's ``ShortestPathFollower`` wraps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from finevln.core.actions import Action, Observation
from finevln.core.config import ConfigError
from finevln.envs.base import EpisodeSteps
import finevln.envs.habitat.geometry as geometry
from finevln.envs.habitat.config import (ACTIONS_BY_NAME, HABITAT_ACTIONS, HabitatTaskConfig, require_habitat_sim,
                                         task_config)
from finevln.envs.habitat.episodes import check_dataset_version, resolve_scene
from finevln.envs.habitat.follower import WaypointCursor
from finevln.envs.habitat.semantics import CategoryTable, boxes_by_category, category_table, scene_instances


@dataclass(frozen=True)
class HabitatState:
    """Everything that changes during an episode (the scene is static)."""

    scene_path: str
    episode_id: str | None
    position: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # [x, y, z, w]
    step: int
    done: bool
    stopped: bool
    waypoint_index: int = 0


class HabitatNavEnv(EpisodeSteps):
    """``NavEnv`` over Matterport3D scenes under ``scenes_dir`` (habitat's
    ``data/scene_datasets``)."""

    def __init__(self, config: HabitatTaskConfig, scenes_dir: str | Path) -> None:
        import importlib

        self._hs = require_habitat_sim()
        self._common = importlib.import_module("habitat_sim.utils.common")  # quat_from_coeffs / quat_to_coeffs
        self.config = config
        self.scenes_dir = Path(scenes_dir)
        if not self.scenes_dir.is_dir():
            raise FileNotFoundError(f"scenes directory {self.scenes_dir} does not exist")
        self.intrinsics = config.intrinsics
        self._sim: Any = None
        self._scene_path: Path | None = None
        self._categories = CategoryTable((), np.zeros(0, dtype=np.int64))
        self.episode: Any = None
        self._goal = np.zeros(3)
        self._cursor: WaypointCursor | None = None
        self._follower: Any = None
        self._obs: dict[str, Any] | None = None
        self._set_steps()
        self.unreachable_queries = 0  # geodesic queries without a navmesh path (Euclidean used)

    @classmethod
    def from_data_root(cls, data_root: str | Path | None = None, *, scenes_dir: str | Path | None = None,
                       task: str = "r2r", **kwargs: Any) -> "HabitatNavEnv":
        """An env over ``scenes_dir`` for the episodes under ``data_root`` (checked against the
        task's dataset version); ``kwargs`` are ``HabitatTaskConfig`` fields (``width``...)."""
        if scenes_dir is None:
            raise ConfigError("the habitat environment needs scenes_dir (finevln eval/collect --scenes DIR: habitat's "
                              "data/scene_datasets with mp3d/<scan>/<scan>.glb)")
        cfg = task_config(task, **kwargs)
        if data_root is not None:
            check_dataset_version(data_root, cfg.dataset_version)
        return cls(cfg, scenes_dir)

    # --- simulator ----------------------------------------------------------------------------
    def _sim_config(self, scene_path: Path) -> Any:
        hs, cfg = self._hs, self.config
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = str(scene_path)
        if cfg.scene_dataset_config:
            sim_cfg.scene_dataset_config_file = cfg.scene_dataset_config
        sim_cfg.gpu_device_id = cfg.gpu_device_id
        sim_cfg.allow_sliding = cfg.allow_sliding
        sim_cfg.enable_physics = False
        kinds = [("rgb", hs.SensorType.COLOR), ("depth", hs.SensorType.DEPTH)]
        if cfg.semantic:
            kinds.append(("semantic", hs.SensorType.SEMANTIC))
        sensors = []
        for uuid, kind in kinds:
            spec = hs.CameraSensorSpec()
            spec.uuid = uuid
            spec.sensor_type = kind
            spec.sensor_subtype = hs.SensorSubType.PINHOLE
            spec.resolution = [cfg.height, cfg.width]
            spec.position = [0.0, cfg.sensor_height_m, 0.0]
            spec.hfov = cfg.hfov_deg
            sensors.append(spec)
        agent_cfg = hs.agent.AgentConfiguration()
        agent_cfg.height = cfg.agent_height_m
        agent_cfg.radius = cfg.agent_radius_m
        agent_cfg.sensor_specifications = sensors
        agent_cfg.action_space = {
            "move_forward": hs.agent.ActionSpec("move_forward", hs.agent.ActuationSpec(amount=cfg.forward_step_m)),
            "turn_left": hs.agent.ActionSpec("turn_left", hs.agent.ActuationSpec(amount=cfg.turn_step_deg)),
            "turn_right": hs.agent.ActionSpec("turn_right", hs.agent.ActuationSpec(amount=cfg.turn_step_deg)),
        }
        return hs.Configuration(sim_cfg, [agent_cfg])

    def load_scene(self, scene_id: str) -> None:
        path = resolve_scene(self.scenes_dir, scene_id)
        if self._sim is not None and path == self._scene_path:
            return
        conf = self._sim_config(path)
        if self._sim is None:
            self._sim = self._hs.Simulator(conf)
        else:
            self._sim.reconfigure(conf)
        self._scene_path = path
        if not self._sim.pathfinder.is_loaded:
            raise FileNotFoundError(f"scene {scene_id!r}: no navmesh loaded for {path} (expected "
                                    f"{path.with_suffix('.navmesh')} next to it)")
        instances = scene_instances(self._sim.semantic_scene) if self.config.semantic else []
        self._categories = category_table(instances, self.config.ignore_categories)
        self._follower = None

    @property
    def _agent(self) -> Any:
        return self._sim.get_agent(0)

    def _set_agent(self, position: Any, q_xyzw: Any) -> None:
        state = self._hs.AgentState()
        state.position = np.asarray(position, dtype=np.float32)
        state.rotation = self._common.quat_from_coeffs(np.asarray(q_xyzw, dtype=np.float64))
        self._agent.set_state(state, reset_sensors=True)

    def _agent_pose(self) -> tuple[np.ndarray, np.ndarray]:
        st = self._agent.get_state()
        return (np.asarray(st.position, dtype=np.float64),
                np.asarray(self._common.quat_to_coeffs(st.rotation), dtype=np.float64))

    # --- episode control ----------------------------------------------------------------------
    def reset(self, episode: Any) -> Observation:
        self.load_scene(episode.scene_id)
        self.episode = episode
        self._goal = np.asarray(episode.goal_position, dtype=np.float64)
        waypoints = list(episode.reference_path[1:]) or [episode.goal_position]
        self._cursor = WaypointCursor(np.asarray(waypoints, dtype=np.float64), self.config.expert_goal_radius_m)
        self._follower = None
        self._set_agent(episode.start_position, geometry.yaw_to_quaternion(episode.start_yaw))
        self._set_steps()
        self._obs = self._sim.get_sensor_observations()
        return self._observation()

    def _check_running(self) -> None:
        if self._sim is None or self.episode is None:
            raise RuntimeError("call reset(episode) first")
        super()._check_running()

    def step(self, action: int) -> Observation:
        self._check_running()
        a = Action(int(action))
        if a == Action.STOP:
            self._stopped = True
        else:
            self._obs = self._sim.step(HABITAT_ACTIONS[a])
        return self._advance()

    def move(self, forward_m: float, turn_rad: float) -> Observation:
        """Turn by ``turn_rad`` (positive = left), then move ``forward_m`` along the navmesh
        (``pathfinder.try_step``: sliding along walls when the task allows it)."""
        self._check_running()
        pos, q = self._agent_pose()
        yaw = geometry.yaw_of(q) + float(turn_rad)
        target = pos + geometry.heading_after(yaw, float(forward_m))
        pf = self._sim.pathfinder
        end = pf.try_step(pos, target) if self.config.allow_sliding else pf.try_step_no_sliding(pos, target)
        self._set_agent(np.asarray(end, dtype=np.float64), geometry.yaw_to_quaternion(yaw))
        self._obs = self._sim.get_sensor_observations()
        return self._advance()

    def entity_names(self) -> dict[int, str]:
        """{entity id: Matterport3D category name} of the current scene."""
        return self._categories.entity_names()

    def geodesic_distance(self, position: np.ndarray | None = None) -> float:
        if self._sim is None or self.episode is None:
            raise RuntimeError("geodesic_distance needs an episode: call reset(episode) first")
        p = self._agent_pose()[0] if position is None else np.asarray(position, dtype=np.float64)
        path = self._hs.ShortestPath()
        path.requested_start = np.asarray(p, dtype=np.float32)
        path.requested_end = np.asarray(self._goal, dtype=np.float32)
        found = self._sim.pathfinder.find_path(path)
        d = float(path.geodesic_distance) if found else math.inf
        if not math.isfinite(d):  # off the navmesh: habitat-lab reports inf, which no mean survives
            self.unreachable_queries += 1
            d = float(np.linalg.norm(p - self._goal))
        return d

    # --- expert -------------------------------------------------------------------------------
    def expert_action(self) -> int:
        """The next action of the shortest-path expert: habitat-sim's greedy geodesic follower
        towards the goal (``expert="shortest_path"``, VLN-CE's oracle action) or towards each
        reference-path waypoint in turn (``"reference_path"``, so the demonstration follows
        the instruction's route); STOP at the goal."""
        self._check_running()
        if self._follower is None:
            self._follower = self._hs.nav.GreedyGeodesicFollower(
                self._sim.pathfinder, self._agent, goal_radius=self.config.expert_goal_radius_m,
                stop_key="stop", forward_key="move_forward", left_key="turn_left", right_key="turn_right")
        pos = self._agent_pose()[0]
        if self.config.expert == "shortest_path":
            targets = [self._goal]
        else:
            assert self._cursor is not None
            self._cursor.advance(pos)
            targets = self._cursor.remaining()
        for target in targets:
            try:
                key = self._follower.next_action_along(np.asarray(target, dtype=np.float32))
            except Exception as e:  # habitat_sim.errors.GreedyFollowerError
                if type(e).__name__ != "GreedyFollowerError":
                    raise
                raise RuntimeError(f"episode {self.episode.episode_id}: the greedy follower found no path to "
                                   f"{np.round(target, 3).tolist()} ({e})") from e
            if key is not None and key != "stop":
                return int(ACTIONS_BY_NAME[key])
            if self._cursor is not None and self.config.expert == "reference_path":
                self._cursor.skip()  # this waypoint is reached: on to the next one
        return int(Action.STOP)

    # --- state --------------------------------------------------------------------------------
    def snapshot(self) -> HabitatState:
        pos, q = self._agent_pose()
        return HabitatState(str(self._scene_path), self.episode.episode_id if self.episode else None,
                            tuple(map(float, pos)), tuple(map(float, q)), self._step, self._done, self._stopped,
                            self._cursor.index if self._cursor else 0)  # type: ignore[arg-type]

    def restore(self, state: HabitatState) -> Observation:
        if self._scene_path is None or state.scene_path != str(self._scene_path):
            if self.episode is None:
                raise RuntimeError("restore needs the episode's scene: call reset(episode) first")
            self.load_scene(self.episode.scene_id)
        self._set_agent(state.position, state.rotation)
        self._set_steps(state.step, state.done, state.stopped)
        if self._cursor is not None:
            self._cursor.index = state.waypoint_index
        self._follower = None
        self._obs = self._sim.get_sensor_observations()
        return self._observation()

    # --- observations ---------------------------------------------------------------------------
    def observe(self) -> Observation:
        obs = self._obs if self._obs is not None else self._sim.get_sensor_observations()
        return observation_from_sensors(obs, self._agent.get_state(), self._common.quat_to_coeffs,
                                        self.config, self._categories, self._step)

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None


def observation_from_sensors(obs: dict[str, Any], agent_state: Any, to_coeffs: Any, cfg: HabitatTaskConfig,
                             categories: CategoryTable, step: int) -> Observation:
    """finevln's ``Observation`` from habitat-sim's sensor dict and agent state (pure: testable
    with arrays and a stand-in state). The pose is the ``rgb`` sensor's world pose when the
    state has it, else the level camera above the agent."""
    rgb = np.asarray(obs["rgb"])[..., :3].astype(np.uint8)
    depth = np.asarray(obs["depth"], dtype=np.float32)
    if depth.ndim == 3:
        depth = depth[..., 0]
    depth = np.clip(depth, cfg.min_depth_m, cfg.max_depth_m)
    position = np.asarray(agent_state.position, dtype=np.float64)
    yaw = geometry.yaw_of(to_coeffs(agent_state.rotation))
    sensor = (getattr(agent_state, "sensor_states", None) or {}).get("rgb")
    if sensor is not None:
        pose = geometry.camera_pose(np.asarray(sensor.position, dtype=np.float64), to_coeffs(sensor.rotation))
    else:
        pose = geometry.agent_camera_pose(position, yaw, cfg.sensor_height_m)
    if "semantic" in obs:
        boxes, visible = boxes_by_category(np.asarray(obs["semantic"]), categories, cfg.min_visible_pixels)
    else:
        boxes, visible = np.zeros((len(categories.names), 4), np.float32), np.zeros(len(categories.names), bool)
    return Observation(rgb=rgb, depth=depth, pose=pose, intrinsics=cfg.intrinsics, position=position, yaw=float(yaw),
                       boxes=boxes, visible=visible, entity_ids=categories.entity_ids, step=step)
