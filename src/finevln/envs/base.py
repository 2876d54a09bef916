"""The ``NavEnv`` protocol: what every navigation environment offers (the embedded
MiniWorld houses, a Habitat VLN-CE adapter, or a user's own).

Conventions (shared with Habitat / VLN-CE): y is up; positions are ``[x, y, z]`` of the
agent's base on the floor (y = 0 in the embedded houses); yaw is a rotation about +y in
radians, MiniWorld's ``agent.dir``, facing ``(cos yaw, 0, -sin yaw)``. Camera poses are
4x4 camera-to-world matrices in the OpenCV camera convention (x right, y down, z forward).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Any, Iterator, Protocol, runtime_checkable

import numpy as np

from finevln.core.actions import Observation


@runtime_checkable
class NavEnv(Protocol):
    """A navigation environment. One instance per process for MiniWorld (shared GL state)."""

    def reset(self, episode: Any) -> Observation:
        """Place the agent at the episode's start (building its scene if needed)."""

    def step(self, action: int) -> Observation:
        """Apply one discrete action (``Action``). STOP marks the episode done."""

    def move(self, forward_m: float, turn_rad: float) -> Observation:
        """Continuous motion for trajectory policies: turn by ``turn_rad`` (positive = left),
        then move ``forward_m`` along the new heading, with collision handling."""

    def geodesic_distance(self, position: np.ndarray | None = None) -> float:
        """Shortest-path distance (metres) from ``position`` (default: the agent) to the goal."""

    def snapshot(self) -> Any:
        """Full simulator state, so ``restore`` replays any other actions bit-identically."""

    def restore(self, state: Any) -> Observation:
        """Return to a ``snapshot`` and give the observation there."""

    @property
    def done(self) -> bool:
        """True once STOP was called or the step limit was reached."""

    def close(self) -> None: ...


class EpisodeSteps:
    """The step bookkeeping every env keeps the same way (a base class of ``MiniWorldNavEnv``
    and ``HabitatNavEnv``): the step count, STOP, the step limit (``self.config.max_steps``) and
    the error for an action after the episode ended. An env calls ``_set_steps()`` when an
    episode starts (``restore``: with the snapshot's values), ``_check_running()`` before an
    action, sets ``_stopped`` on STOP and returns ``_advance()`` after each action."""

    config: Any
    episode: Any = None
    _step: int = 0
    _done: bool = False
    _stopped: bool = False
    _observing: bool = True  # False inside unobserved(): actions move the agent, nothing is rendered

    @contextmanager
    def unobserved(self) -> Iterator["EpisodeSteps"]:
        """Inside, ``reset``, ``set_pose``, ``restore`` and the actions move the agent (and count
        steps) as always but render nothing and return None. The simulator world model replays
        a counterfactual's prefix this way: those frames are never read, and rendering is most of
        what a replayed step costs. Rendering has no effect on the state, so the frames observed
        after leaving are the same bit for bit (tests/worldmodels/test_simulator.py)."""
        before, self._observing = self._observing, False
        try:
            yield self
        finally:
            self._observing = before

    def _observation(self) -> Observation | None:
        return self.observe() if self._observing else None

    def _set_steps(self, step: int = 0, done: bool = False, stopped: bool = False) -> None:
        self._step, self._done, self._stopped = int(step), bool(done), bool(stopped)

    def _where(self) -> str:
        """What the error for an action after the end names: the episode."""
        return str(self.episode.episode_id) if self.episode is not None else "(none)"

    def _check_running(self) -> None:
        if self._done:
            raise RuntimeError(f"episode {self._where()}: step after the episode ended (STOP or "
                               f"max_steps={self.config.max_steps}); call reset")

    def _advance(self) -> Observation:
        """One action taken: count it, end the episode on STOP or at the step limit, observe."""
        self._step += 1
        self._done = self._stopped or self._step >= self.config.max_steps
        return self._observation()

    def observe(self) -> Observation:
        raise NotImplementedError

    @property
    def done(self) -> bool:
        """True once STOP was called or the step limit was reached."""
        return self._done

    @property
    def stopped(self) -> bool:
        """STOP was called (VLN-CE success needs it)."""
        return self._stopped

    @property
    def num_steps(self) -> int:
        return self._step
