"""The simulator as the world model W (the embedded benchmark, Habitat): snapshot / restore of
a ``NavEnv`` replays the demonstrated prefix bit-identically, then steps the perturbed actions."""

from __future__ import annotations

from contextlib import nullcontext
from typing import Any, Callable

import numpy as np

from finevln.core.episodes import Episode
from finevln.worldmodels.base import Rollout, RolloutContext


class SimulatorWorldModel:
    """The simulator as W (the embedded benchmark): restores the env state at
    ``t + keep_from`` and steps the remaining actions. States along the demonstrated prefix
    are snapshotted once per episode (one replay), so each anchor costs
    ``len(actions) - keep_from`` simulator steps.

    ``env_factory((H, W)) -> NavEnv`` instead of ``env`` builds the env on the first rollout,
    at the resolution of the demonstration's frames (``RolloutContext.context_frames``)."""

    def __init__(self, env: Any = None, identity: str = "simulator", *,
                 env_factory: Callable[[tuple[int, int]], Any] | None = None) -> None:
        if env is None and env_factory is None:
            raise TypeError("SimulatorWorldModel needs a NavEnv (env=) or an env_factory")
        if env is not None:
            self._check(env)
        self.env = env
        self._factory = env_factory
        self._identity = identity
        self._episode_id: str | None = None
        self._replayed: list[int] = []  # actions replayed from the episode start
        self._states: list[Any] = []  # _states[u] = snapshot at frame u of that replay

    @staticmethod
    def _check(env: Any) -> None:
        for name in ("reset", "step", "snapshot", "restore"):
            if not callable(getattr(env, name, None)):
                raise TypeError(f"SimulatorWorldModel needs a NavEnv with {name}(); got {type(env).__name__}")

    @property
    def identity(self) -> str:
        return self._identity

    def _unobserved(self) -> Any:
        """The env's ``unobserved()`` (``EpisodeSteps``: move without rendering), or nothing for
        an env without it (a user's own ``NavEnv``): its frames are then rendered and dropped."""
        unobserved = getattr(self.env, "unobserved", None)
        return unobserved() if callable(unobserved) else nullcontext()

    def _state_after(self, episode: Episode, prefix: np.ndarray) -> Any:
        prefix = [int(a) for a in prefix]
        if self._episode_id != episode.episode_id or not self._states:
            self.env.reset(episode)
            self._episode_id, self._replayed, self._states = episode.episode_id, [], [self.env.snapshot()]
        shared = 0
        while shared < min(len(prefix), len(self._replayed)) and prefix[shared] == self._replayed[shared]:
            shared += 1
        if shared == len(prefix):
            return self._states[shared]
        self.env.restore(self._states[shared])
        del self._replayed[shared:], self._states[shared + 1 :]
        for a in prefix[shared:]:
            self.env.step(a)
            self._replayed.append(a)
            self._states.append(self.env.snapshot())
        return self._states[-1]

    def _place(self, context: RolloutContext, before: np.ndarray) -> None:
        """The agent at ``context.pose`` in its episode (the episode's scene and goal), then
        ``before`` stepped: a DAgger rollout's o_t, which replaying actions cannot reach."""
        if not callable(getattr(self.env, "set_pose", None)):
            raise ValueError(f"{type(self.env).__name__} cannot put the agent at a recorded pose (set_pose); the "
                             "simulator world model needs it for a rollout's visited states")
        self.env.reset(context.episode)
        position, yaw = context.pose
        self.env.set_pose(np.asarray(position, np.float64), float(yaw))
        for a in before:
            self.env.step(int(a))

    def rollout(self, context: RolloutContext, actions: np.ndarray, keep_from: int = 0) -> Rollout:
        actions = np.asarray(actions, dtype=np.int64)
        if self.env is None:
            if context.context_frames is None or not len(context.context_frames):
                raise ValueError("SimulatorWorldModel(env_factory=...) needs context frames to pick the resolution")
            self.env = self._factory(tuple(int(v) for v in context.context_frames.shape[1:3]))
            self._check(self.env)
        with self._unobserved():  # the frames up to the first kept one are never read
            if context.pose is None:
                prefix = np.concatenate([np.asarray(context.past_actions, np.int64), actions[:keep_from]])
                self.env.restore(self._state_after(context.episode, prefix))
            else:
                self._place(context, actions[:keep_from])
        rgb, boxes, visible, ids = [], [], [], None
        for a in actions[keep_from:]:
            obs = self.env.step(int(a))
            rgb.append(np.asarray(obs.rgb))
            if obs.has_instance_boxes:  # an env without instance boxes gives frames only (re-detect on them)
                boxes.append(np.asarray(obs.boxes, np.float32))
                visible.append(np.asarray(obs.visible, bool))
                ids = np.asarray(obs.entity_ids)
        steps = context.step + keep_from + 1 + np.arange(len(rgb), dtype=np.int64)
        if not rgb:
            return Rollout(rgb=np.zeros((0, 1, 1, 3), np.uint8), steps=steps)
        if not boxes:
            return Rollout(np.stack(rgb), steps)
        return Rollout(np.stack(rgb), steps, np.stack(boxes), np.stack(visible), ids)
