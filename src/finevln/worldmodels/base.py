"""The ``WorldModel`` protocol: an action-conditioned rollout model that makes FINE's same-scene
counterfactuals (Sec. "Same-scene counterfactuals"): from o_t, apply a perturbed action
sequence and return the frames after divergence. The simulator is one (``simulator``); a
learned video model (the paper's NanoWM) is another, for demonstrations without a simulator.

A learned model must be trained on the training split only, and on the demonstrations of the
budget it serves, so that negatives never leak data; its ``identity`` goes into the prepared
store's manifest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from finevln.core.episodes import Episode


@dataclass
class RolloutContext:
    """Where a rollout starts: o_t of one demonstration."""

    episode: Episode
    step: int  # t
    past_actions: np.ndarray  # (t,) a_0..a_{t-1}: the simulator replays them to reach o_t
    context_frames: np.ndarray | None = None  # (c, H, W, 3) uint8 o_{t-c+1..t}, learned models
    # the agent's pose at o_t ((x, y, z), yaw) where the actions before t cannot be replayed (a
    # DAgger rollout's continuous moves): the simulator puts the agent there instead
    pose: tuple[np.ndarray, float] | None = None


@dataclass
class Rollout:
    """Frames produced by ``actions[keep_from:]``: ``rgb[i]`` is frame ``steps[i]``."""

    rgb: np.ndarray  # (n, H, W, 3) uint8
    steps: np.ndarray  # (n,) int64 absolute frame index t~
    boxes: np.ndarray | None = None  # (n, E, 4) simulator instance boxes (re-detection)
    visible: np.ndarray | None = None  # (n, E) bool
    entity_ids: np.ndarray | None = None  # (E,)


class NonFiniteRollout(ValueError):
    """A rollout whose generated frames are not finite (a learned model that diverged): the
    anchor is skipped and counted (``non_finite_rollout``), and nothing of it is written."""


@runtime_checkable
class WorldModel(Protocol):
    """An action-conditioned rollout model: the simulator, or a learned video model."""

    @property
    def identity(self) -> str: ...

    def rollout(self, context: RolloutContext, actions: np.ndarray, keep_from: int = 0) -> Rollout:
        """Apply ``actions`` from o_t; return the frames after ``actions[keep_from:]``."""
