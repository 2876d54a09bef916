"""The DAgger tests' shared fixture: a round-0 policy on the tiny preset (helpers in
tests/helpers/dagger_helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dagger_helpers import tiny_cfg


@pytest.fixture(scope="module")
def round0(tiny_pipeline, tmp_path_factory):
    """A baseline's round 0 on the tiny preset (its final checkpoint): the learner of round 1."""
    from finevln.train.loop import train

    out = tmp_path_factory.mktemp("round0")
    return Path(train(tiny_cfg(tiny_pipeline, out, "fine.method=baseline")).checkpoint)
