"""SIGKILL a training run mid-way, rerun the same command: the losses, step for step, equal an
uninterrupted run's."""

import csv
import os
import signal
import subprocess
import time

import pytest

from train_helpers import PYTHON, REPO, subprocess_env

CONFIG = REPO / "experiments" / "tiny_continuous.yaml"  # the flow head draws noise: RNG state must resume too


def command(out):
    return [PYTHON, "-m", "finevln", "train", str(CONFIG), f"output_dir={out}", "train.steps=120",
            "train.ckpt_every=10", "train.log_every=1"]


def losses(out):
    keep = ("step", "loss", "L_action", "flow_mse", "stop_bce", "grad_norm", "lr_lm")
    return [{k: r[k] for k in keep} for r in csv.DictReader(open(out / "metrics.csv"))]


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    env = subprocess_env()
    ref = tmp_path / "ref"
    subprocess.run(command(ref), env=env, check=True, capture_output=True, timeout=300)

    run = tmp_path / "killed"
    proc = subprocess.Popen(command(run), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        log = run / "metrics.csv"
        if log.is_file() and sum(1 for _ in open(log)) > 35:  # past a few checkpoints, mid-run
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = sum(1 for _ in open(run / "metrics.csv")) - 1
    assert 0 < killed_at < 120

    subprocess.run(command(run), env=env, check=True, capture_output=True, timeout=300)
    assert losses(run) == losses(ref)
