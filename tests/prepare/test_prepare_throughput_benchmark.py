"""benchmarks/prepare_throughput.py with no data (scripted routes in procedural houses), on one
episode: it still runs end to end and ends in one JSON line (numbers not asserted)."""

import json

import pytest
from script_helpers import load_script

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def test_runs_on_one_scripted_episode(capsys):
    module = load_script("benchmarks/prepare_throughput.py")
    assert module.main(["--episodes", "1", "--naive-episodes", "1", "--threads", "1"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["episodes"] == 1 and result["frames"] > 0
    assert result["frames_per_s_with_world_model"] > 0 and result["loader_samples_per_s"] > 0
    prefix = result["world_model_unobserved_prefix"]
    assert prefix["identical"] and prefix["replay_rollouts_speedup"] > 0 and prefix["pose_rollouts_speedup"] > 0
