"""torchrun --nproc_per_node 2 (gloo) equals one process with the same global batch."""

import shutil
import subprocess

import pytest
import torch
from safetensors.torch import load_file

from train_helpers import PYTHON, TINY, subprocess_env


@pytest.mark.distributed
@pytest.mark.slow
def test_two_process_gloo_matches_one_process(tmp_path):
    if shutil.which("torchrun") is None and not (torch.distributed.is_available()):
        pytest.skip("torch.distributed is not available")
    common = [str(TINY), "train.steps=6", "train.batch_size=8", "train.ckpt_every=6", "train.log_every=1",
              "train.device=cpu"]
    env = subprocess_env()
    one = subprocess.run([PYTHON, "-m", "finevln", "train", *common, f"output_dir={tmp_path / 'one'}"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr[-2000:]
    two = subprocess.run([PYTHON, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                          "-m", "finevln", "train", *common, f"output_dir={tmp_path / 'two'}"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-3000:]
    a = load_file(str(tmp_path / "one" / "checkpoints" / "step_00000006" / "model.safetensors"))
    b = load_file(str(tmp_path / "two" / "checkpoints" / "step_00000006" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-5, rtol=0), (k, (a[k] - b[k]).abs().max())
    # the logged losses (averaged over ranks) follow the one-process run too
    import csv

    la = [float(r["loss"]) for r in csv.DictReader(open(tmp_path / "one" / "metrics.csv"))]
    lb = [float(r["loss"]) for r in csv.DictReader(open(tmp_path / "two" / "metrics.csv"))]
    assert len(la) == len(lb) == 6 and max(abs(x - y) for x, y in zip(la, lb)) < 1e-5
    assert la[0] != la[-1]  # it trained
    # both ranks wrote their optimizer/RNG state, rank 0 the model
    assert (tmp_path / "two" / "checkpoints" / "step_00000006" / "state_rank1.safetensors").is_file()
