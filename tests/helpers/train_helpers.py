"""Paths and the child-process environment shared by the trainer tests."""

import os
import sys
from pathlib import Path

import finevln

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "experiments" / "tiny_discrete.yaml"
PYTHON = sys.executable


def subprocess_env() -> dict:
    """Environment for `python -m finevln` / torchrun children: the package importable, 1 thread."""
    env = dict(os.environ)
    src = str(Path(finevln.__file__).resolve().parents[1])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOKENIZERS_PARALLELISM="false")
    return env
