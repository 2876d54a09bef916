"""benchmarks/world_model.py on the tiny preset's data root: it trains the learned world model
(one short epoch), compares it with the simulator and ends in one JSON line (numbers not
asserted)."""

import json

import pytest
from script_helpers import load_script

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def test_runs_on_the_tiny_preset(tiny_pipeline, tmp_path, capsys):
    module = load_script("benchmarks/world_model.py")
    module.main(["--data", str(tiny_pipeline), "--budget", "D30", "--epochs", "1", "--samples-per-epoch", "32",
                 "--episodes", "1", "--cf-episodes", "1", "--out", str(tmp_path / "wm"),
                 "--png", str(tmp_path / "rollouts.png")])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["benchmark"] == "world_model" and result["budget"] == "D30"
    assert (tmp_path / "rollouts.png").exists() or "psnr_gain_over_copy_db" in result
