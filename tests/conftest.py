"""Test-suite set-up: the shared helpers in tests/helpers/ (toy environments and sources, tiny
configs) import as plain modules from any test folder."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "helpers"))

import pytest


@pytest.fixture(scope="session")
def tiny_pipeline(tmp_path_factory):
    """The tiny preset's data root (houses, episodes, tower, budgets, prepared store), built
    once per test session and shared by the demo, reproduce and grounding tests."""
    from finevln.build import ensure_pipeline

    root = tmp_path_factory.mktemp("tiny_pipeline") / "data"
    ensure_pipeline(root, workers=2, preset="tiny", log=lambda m: None)  # 2 prepare shards side by side
    return root
