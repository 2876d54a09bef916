"""Habitat VLN-CE task settings (R2R-CE, RxR-CE) and the lazy import of habitat-sim.

The values are VLN-CE's task configs (github.com/jacobkrantz/VLN-CE,
``habitat_extensions/config/vlnce_task.yaml`` and ``rxr_vlnce_english_task.yaml``) over
habitat-lab 0.1.7's defaults (``habitat/config/default.py``: sensor position [0, 1.25, 0],
agent height 1.5 m and radius 0.1 m, depth 0-10 m):

- R2R-CE: FORWARD 0.25 m, TURN 15 deg, STOP; RGB 224 x 224 and depth 256 x 256, both HFOV 90,
  camera 1.25 m above the floor, sliding on; success 3.0 m; 500 steps. finevln renders RGB and
  depth at one resolution (the depth map is a per-pixel partner of the RGB frame), 224 x 224
  by default; ``depth_width`` / ``depth_height`` are not separate options.
- RxR-CE: TURN 30 deg (forward 0.25 m); RGB and depth 640 x 480, HFOV 79, camera 0.88 m
  (agent height 0.88 m, radius 0.18 m), depth 0.5-5 m, sliding off; success 3.0 m;
  500 steps; episode files ``{split}_{role}.json.gz``; nDTW is the main metric.

habitat-sim is distributed through conda only (no Linux wheel on PyPI), so it is imported the
first time an env is built, never when ``finevln.envs`` is imported.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import numpy as np

from finevln.core.actions import Action
from finevln.core.config import ConfigError, NonNegFloat, OneOf, PosFloat, PosInt, Range, Rule, from_dict

INSTALL_HINT = ("install habitat-sim 0.3.x from conda: `conda install habitat-sim=0.3 withbullet headless "
                "-c conda-forge -c aihabitat` (PyPI has no Linux wheel), in the environment that runs finevln")

# Habitat action names (keys of the agent's action space) of finevln's discrete actions.
HABITAT_ACTIONS: dict[Action, str] = {
    Action.STOP: "stop",
    Action.MOVE_FORWARD: "move_forward",
    Action.TURN_LEFT: "turn_left",
    Action.TURN_RIGHT: "turn_right",
}
ACTIONS_BY_NAME: dict[str, Action] = {v: k for k, v in HABITAT_ACTIONS.items()}


class HabitatUnavailableError(ImportError):
    """habitat-sim is not importable in this Python environment."""


def require_habitat_sim() -> Any:
    """The ``habitat_sim`` module, or an error that says how to install it."""
    try:
        return importlib.import_module("habitat_sim")
    except ImportError as e:
        raise HabitatUnavailableError(f"the Habitat environment needs habitat-sim, which is not importable here "
                                      f"({e}); {INSTALL_HINT}") from e


def habitat_sim_available() -> bool:
    try:
        require_habitat_sim()
        return True
    except HabitatUnavailableError:
        return False


@dataclass(frozen=True)
class HabitatTaskConfig:
    task: Annotated[str, OneOf(TASKS, "tasks")] = "r2r"  # "r2r" (R2R-CE) or "rxr" (RxR-CE)
    width: PosInt = 224
    height: PosInt = 224
    hfov_deg: Annotated[float, Range(gt=0, lt=180)] = 90.0
    sensor_height_m: float = 1.25
    agent_height_m: float = 1.5
    agent_radius_m: float = 0.1
    forward_step_m: PosFloat = 0.25
    turn_step_deg: PosFloat = 15.0
    min_depth_m: NonNegFloat = 0.0
    max_depth_m: float = 10.0
    allow_sliding: bool = True
    success_distance: float = 3.0
    max_steps: PosInt = 500
    dataset_version: str = "R2R_VLNCE_v1-3"  # the directory name VLN-CE's episodes come in
    semantic: bool = True  # render the semantic sensor for landmark boxes
    # a category counts as visible when its largest instance covers at least this many pixels
    min_visible_pixels: int = 20
    # structural / unlabelled Matterport3D categories that are never landmarks
    ignore_categories: tuple[str, ...] = ("", "void", "unlabeled", "misc", "objects", "wall", "floor", "ceiling")
    expert: Literal["reference_path", "shortest_path"] = "reference_path"  # collect: "reference_path" (waypoint by waypoint) or "shortest_path"
    expert_goal_radius_m: float = 0.5  # VLN-CE's oracle follower radius (GOAL_RADIUS, default 0.5)
    gpu_device_id: int = 0
    scene_dataset_config: str = ""  # optional mp3d.scene_dataset_config.json

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("max_depth_m", lambda c: c.min_depth_m < c.max_depth_m,
             "the depth range must satisfy min_depth_m < max_depth_m, got {min_depth_m}..{max_depth_m}"),
    )

    @property
    def intrinsics(self) -> np.ndarray:
        return intrinsics_from_hfov(self.width, self.height, self.hfov_deg)

    @property
    def camera_key(self) -> str:
        """The LeRobot camera name of InternData-N1 (``125cm_0deg`` for R2R-CE's camera)."""
        return f"{round(self.sensor_height_m * 100)}cm_0deg"


TASKS: dict[str, dict[str, Any]] = {
    "r2r": {},
    "rxr": dict(width=640, height=480, hfov_deg=79.0, sensor_height_m=0.88, agent_height_m=0.88, agent_radius_m=0.18,
                turn_step_deg=30.0, min_depth_m=0.5, max_depth_m=5.0, allow_sliding=False, dataset_version="RxR_VLNCE_v0"),
}


def task_config(task: str = "r2r", **overrides: Any) -> HabitatTaskConfig:
    """The preset of ``task`` with ``overrides`` (field names of ``HabitatTaskConfig``)."""
    if task not in TASKS:
        raise ConfigError(f"habitat task {task!r} is unknown; known tasks: {', '.join(sorted(TASKS))}")
    return from_dict(HabitatTaskConfig, {**TASKS[task], "task": task, **overrides}, "habitat")


def intrinsics_from_hfov(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Pinhole K of a Habitat camera: square pixels (habitat-sim derives the vertical FOV from the
    horizontal one and the aspect ratio), principal point at the image centre."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
