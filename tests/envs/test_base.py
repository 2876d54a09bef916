"""The step bookkeeping every env shares (``EpisodeSteps``): each action counts one step, STOP
or the step limit ends the episode, an action after the end raises naming the episode, and a
restored snapshot continues from its counts. The Habitat adapter's use of it runs here without
habitat-sim (a stand-in simulator)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from finevln.core.actions import Action
from finevln.envs.base import EpisodeSteps


class _Counter(EpisodeSteps):
    def __init__(self, max_steps: int) -> None:
        self.config = SimpleNamespace(max_steps=max_steps)
        self.episode = SimpleNamespace(episode_id="ep7")
        self._set_steps()

    def observe(self) -> int:
        return self._step

    def step(self, action: int) -> int:
        self._check_running()
        if action == Action.STOP:
            self._stopped = True
        return self._advance()


def test_stop_and_the_step_limit_end_the_episode():
    env = _Counter(max_steps=3)
    assert env.step(Action.MOVE_FORWARD) == 1 and not env.done and env.num_steps == 1
    assert env.step(Action.STOP) == 2 and env.done and env.stopped
    with pytest.raises(RuntimeError, match=r"episode ep7: step after the episode ended .*max_steps=3"):
        env.step(Action.MOVE_FORWARD)
    env._set_steps(1, False, False)  # restore a snapshot taken after one step
    env.step(Action.TURN_LEFT)
    assert env.step(Action.TURN_LEFT) == 3 and env.done and not env.stopped  # the limit, not STOP


def test_habitat_env_keeps_the_same_bookkeeping():
    from finevln.envs.habitat.config import task_config
    from finevln.envs.habitat.env import HabitatNavEnv

    env = HabitatNavEnv.__new__(HabitatNavEnv)  # no habitat-sim here: a stand-in simulator
    env.config, env._sim, env.episode = task_config("r2r", max_steps=2), None, None
    env._set_steps()
    with pytest.raises(RuntimeError, match=r"call reset\(episode\) first"):
        env.step(Action.MOVE_FORWARD)
    env._sim = SimpleNamespace(step=lambda name: {"moved": name})
    env.episode = SimpleNamespace(episode_id="r2r_1")
    env.observe = lambda: env._obs
    assert env.step(Action.MOVE_FORWARD) == {"moved": "move_forward"} and env.num_steps == 1 and not env.done
    env.step(Action.STOP)
    assert env.done and env.stopped and env.num_steps == 2
    with pytest.raises(RuntimeError, match="episode r2r_1: step after the episode ended"):
        env.step(Action.TURN_LEFT)
