"""Every ``ENVS`` entry passes the NavEnv contract where its simulator can run: MiniWorld here,
Habitat where habitat-sim is importable and a scene is given (FINEVLN_HABITAT_SCENES: habitat's
data/scene_datasets; FINEVLN_HABITAT_EPISODES + FINEVLN_HABITAT_SPLIT: VLN-CE episodes)."""

from __future__ import annotations

import math
import os

import pytest

from finevln.core.episodes import Episode
from finevln.envs import ENVS
from finevln.envs.habitat.config import habitat_sim_available
from nav_contract import check_nav_env


def _miniworld(request):
    from finevln.datasets.scenes import RoomSpec, SceneSpec, EntitySpec

    spec = SceneSpec("contract_room", (RoomSpec(0, 0.0, 6.0, 0.0, 6.0),), (),
                     (EntitySpec(1, "red box", "box", "red", (3.0, 0.0, 1.0), (0.6, 0.6, 0.6), 0.0, 0.4243),))
    ep = Episode("c0", "c0", spec.scene_id, "test", "", (3.0, 0.0, 4.5), math.pi / 2, (3.0, 0.0, 2.0), 1.5,
                 ((3.0, 0.0, 4.5), (3.0, 0.0, 2.0)), 2.5)
    env = request.getfixturevalue("sim_env")
    return env, ep, {"scene": spec}, env.config.turn_step_deg, False


def _habitat(request):
    if not habitat_sim_available():
        pytest.skip("habitat-sim is not importable here (conda-only, no Linux wheel on PyPI); the Habitat env is "
                    "checked by its pure-part tests (tests/envs/test_habitat_*.py)")
    scenes, episodes = os.environ.get("FINEVLN_HABITAT_SCENES"), os.environ.get("FINEVLN_HABITAT_EPISODES")
    if not scenes or not episodes:
        pytest.skip("habitat-sim is importable but FINEVLN_HABITAT_SCENES / FINEVLN_HABITAT_EPISODES are not set")
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env

    split = os.environ.get("FINEVLN_HABITAT_SPLIT", "val_unseen")
    ep = sorted(open_dataset(episodes, split).episodes, key=lambda e: e.episode_id)[0]
    env = make_env(episodes, name="habitat", scenes_dir=scenes)
    return env, ep, {}, env.config.turn_step_deg, True


PROVIDERS = {"miniworld": _miniworld, "habitat": _habitat}


def test_every_env_has_a_contract_provider():
    assert set(PROVIDERS) == set(ENVS)


@pytest.mark.sim
@pytest.mark.parametrize("name", sorted(ENVS))
def test_navenv_contract(name, request):
    env, episode, reset_kwargs, turn_deg, owned = PROVIDERS[name](request)
    try:
        check_nav_env(env, episode, turn_deg, **reset_kwargs)
    finally:
        if owned:
            env.close()
