"""benchmarks/eval_throughput.py with no data (a tiny benchmark it generates): it runs and ends
in one JSON line."""

import json

import pytest
from script_helpers import load_script

pytestmark = pytest.mark.sim


def test_runs_on_two_generated_episodes(capsys):
    module = load_script("benchmarks/eval_throughput.py")
    module.main(["--episodes", "2"])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["workers_1"]["episodes"] == 2 and result["ratio_2_over_1"] > 0
