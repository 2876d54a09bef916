"""Typed episodes and demonstrations: what the readers return and what everything
downstream (preparation, training, evaluation) consumes.

Frame convention: a demonstration of T + 1 frames has T + 1 actions; frame t is the
observation *before* action t, and the last action is STOP. ``t+ = min(t + k, T)`` in the
paper indexes these frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Entity:
    """A named object in a scene (instruction landmark or distractor)."""

    entity_id: int
    name: str  # what a person calls it: "red box", "office chair"
    category: str  # "box", "ball", "office_chair", ...
    color: str | None
    position: tuple[float, float, float]  # centre on the floor plane [x, y, z]
    size: tuple[float, float, float]  # axis-aligned extent (sx, sy, sz) in metres


@dataclass(frozen=True)
class Episode:
    """One VLN-CE style episode (fields as in docs/formats.md, plus the simulator's extras)."""

    episode_id: str
    trajectory_id: str
    scene_id: str
    split: str
    instruction: str
    start_position: tuple[float, float, float]
    start_yaw: float  # radians (VLN-CE stores a quaternion; readers convert)
    goal_position: tuple[float, float, float]
    goal_radius: float
    reference_path: tuple[tuple[float, float, float], ...]
    geodesic_distance: float
    # Ground-truth ordered landmark entity ids along the route (for parser evaluation and the
    # "gt" parser); empty for data without annotations (R2R-CE).
    landmark_ids: tuple[int, ...] = ()
    landmark_names: tuple[str, ...] = ()
    # BCP-47 tag of the instruction (RxR-CE: en-US, en-IN, hi-IN, te-IN); "" where unknown
    language: str = ""


@dataclass
class Demonstration:
    """An expert trajectory with its frames. Frames are loaded lazily where the reader can."""

    episode: Episode
    actions: np.ndarray  # (T+1,) int64, last is STOP
    positions: np.ndarray  # (T+1, 3) float64 agent base per frame
    yaws: np.ndarray  # (T+1,) float64
    poses: np.ndarray  # (T+1, 4, 4) float64 camera-to-world
    intrinsics: np.ndarray  # (3, 3) float64
    entity_ids: np.ndarray  # (E,) int64 named entities with per-frame boxes
    entity_names: tuple[str, ...]  # (E,)
    boxes: np.ndarray  # (T+1, E, 4) float32 pixel xyxy
    visible: np.ndarray  # (T+1, E) bool
    waypoints: np.ndarray | None = None  # (T+1, 3) continuous (x, z, yaw) targets, optional
    # A DAgger rollout (the learner's visited states, ``actions`` = the expert's labels there):
    # what was executed from each frame, and the expert's own plan from it. None for a demonstration.
    executed_actions: np.ndarray | None = None  # (T+1,) int64 the discrete action taken; -1 = a continuous move
    label_chunks: np.ndarray | None = None  # (T+1, L) int64 the expert's next L actions from frame t (-100 past its STOP)
    label_trajectory: np.ndarray | None = None  # (T+1, C, 3) float32 its waypoints from frame t (relative_waypoints)
    label_trajectory_mask: np.ndarray | None = None  # (T+1, C) bool
    _rgb: np.ndarray | None = field(default=None, repr=False)  # (T+1, H, W, 3) uint8
    _depth: np.ndarray | None = field(default=None, repr=False)  # (T+1, H, W) float32 metres
    _load_rgb: Callable[[], np.ndarray] | None = field(default=None, repr=False)
    _load_depth: Callable[[], np.ndarray] | None = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return int(len(self.actions))

    @property
    def rgb(self) -> np.ndarray:
        if self._rgb is None:
            if self._load_rgb is None:
                raise ValueError(f"episode {self.episode.episode_id}: no RGB frames stored")
            self._rgb = self._load_rgb()
        return self._rgb

    @property
    def depth(self) -> np.ndarray:
        if self._depth is None:
            if self._load_depth is None:
                raise ValueError(f"episode {self.episode.episode_id}: no depth frames stored")
            self._depth = self._load_depth()
        return self._depth
