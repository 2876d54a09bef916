"""benchmarks/env_throughput.py on a few steps, run as the script it is (its worker processes
import it by name): it runs and ends in one JSON line."""

import json
import os
import subprocess
import sys

import pytest
from script_helpers import ROOT

pytestmark = pytest.mark.sim


def test_runs_on_a_few_steps():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "env_throughput.py"), "--steps", "20",
                          "--episodes", "2", "--width", "64", "--height", "64"],
                         capture_output=True, text=True, timeout=300, env=env, check=True).stdout
    result = json.loads(out.strip().splitlines()[-1])
    assert result["steps_per_s_1proc"] > 0 and result["episodes_per_min"] > 0
