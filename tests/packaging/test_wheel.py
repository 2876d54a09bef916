"""A non-editable install must find everything the package reads at run time: the experiment
configs (package data, found through ``EXPERIMENTS_DIR``) and the weights shipped for the
embedded default (``finevln.core.shipped``). Builds the wheel once and looks
inside it."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from finevln.runner.reproduce import EXPERIMENTS_DIR

REPO = Path(__file__).resolve().parents[2]


def test_experiments_are_found_inside_the_package():
    import finevln

    assert EXPERIMENTS_DIR.is_dir() and (EXPERIMENTS_DIR / "base_discrete.yaml").is_file()
    assert Path(finevln.__file__).parent in EXPERIMENTS_DIR.parents


@pytest.mark.slow
def test_wheel_ships_the_experiment_configs(tmp_path):
    if subprocess.run([sys.executable, "-c", "import setuptools, wheel"], capture_output=True).returncode:
        pytest.skip("setuptools / wheel not installed in this interpreter")
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    (wheel,) = tmp_path.glob("finevln-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {n for n in names if n.startswith("finevln/resources/experiments/")}
    want = {f"finevln/resources/experiments/{p.relative_to(EXPERIMENTS_DIR).as_posix()}"
            for p in EXPERIMENTS_DIR.rglob("*") if p.is_file()}
    assert want and want <= shipped
    from finevln.core.shipped import SHIPPED_ROOT  # the embedded default's weights (finevln.core.shipped)

    weights = {f"finevln/resources/weights/{p.relative_to(SHIPPED_ROOT).as_posix()}"
               for p in SHIPPED_ROOT.rglob("*") if p.is_file()}
    assert weights and weights <= names
