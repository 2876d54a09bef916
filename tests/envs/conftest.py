"""Shared fixtures for the embedded-benchmark tests: one small house and one renderer per
test session (MiniWorld shares GL state inside a process, and start-up costs a second)."""

from __future__ import annotations

import pytest

from finevln.envs.miniworld.houses import HouseConfig, generate_house


@pytest.fixture(scope="session")
def small_house():
    return generate_house("test_house", seed=7, cfg=HouseConfig(min_rooms=3, max_rooms=3, min_landmarks=5, max_landmarks=6))


@pytest.fixture(scope="session")
def sim_env():
    from finevln.envs import make_env

    env = make_env(width=64, height=64)
    yield env
    env.close()
