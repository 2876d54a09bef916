"""Import a script of scripts/ or benchmarks/ as a module, to test its functions."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_script(relative: str):
    """``load_script("benchmarks/train_throughput.py")``: the module, executed (its ``main`` not run)."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
