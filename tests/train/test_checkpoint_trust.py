"""A run folder is data someone may hand over: resuming it runs no code. The per-rank state
is safetensors + JSON (``finevln.core.state``); a pickle planted in its place, or the older
pickled ``state_rank0.pt``, is refused without being unpickled."""

import pathlib
import pickle

import numpy as np
import pytest
import torch

from finevln.core.errors import FinevlnError
from finevln.core.state import load_state, save_state
from finevln.train.checkpoint import latest_checkpoint
from finevln.train.config import load_experiment
from finevln.train.loop import train

from train_helpers import TINY


class Payload:
    """Unpickling this creates ``target``: the proof that a loader ran code from the file."""

    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return pathlib.Path.touch, (pathlib.Path(self.target),)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("trust") / "run"
    train(load_experiment(TINY, [f"output_dir={out}"]), resume=False)
    return out


def _plant(finished_run, tmp_path, name):
    """A copy of the finished run whose rank state is replaced by a pickle payload named ``name``."""
    import shutil

    run = shutil.copytree(finished_run, tmp_path / "run")
    ckpt = latest_checkpoint(run)
    for old in ckpt.glob("state_rank0.*"):
        old.unlink()
    pwned = tmp_path / "pwned"
    torch.save({"optimizer": Payload(pwned)}, ckpt / name)  # what torch.load(weights_only=False) runs
    assert not pwned.exists()
    return run, pwned


def test_state_round_trips_exactly(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), betas=(0.9, 0.95))
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    state = {"optimizer": opt.state_dict(), "numpy": np.random.get_state(), "python": (3, (1, 2), None),
             "step": 7, "curve": [{"loss": 0.1 + 0.2}], "$tensor": float("inf")}
    save_state(tmp_path / "s.safetensors", state)
    back = load_state(tmp_path / "s.safetensors")
    assert list(back["optimizer"]["state"]) == [0, 1] and back["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.95)
    assert torch.equal(back["optimizer"]["state"][0]["exp_avg"], state["optimizer"]["state"][0]["exp_avg"])
    assert back["numpy"][0] == "MT19937" and np.array_equal(back["numpy"][1], state["numpy"][1])
    assert back["numpy"][1].dtype == state["numpy"][1].dtype and isinstance(back["numpy"], tuple)
    assert back["python"] == (3, (1, 2), None) and back["curve"] == state["curve"] and back["step"] == 7
    assert back["$tensor"] == float("inf")
    with pytest.raises(TypeError, match="cannot hold a Payload"):
        save_state(tmp_path / "p.safetensors", {"x": Payload(tmp_path / "never")})


def test_a_pickle_in_place_of_the_state_is_refused_without_running(finished_run, tmp_path):
    run_copy, pwned = _plant(finished_run, tmp_path, "state_rank0.safetensors")
    with pytest.raises(ValueError, match="state_rank0.safetensors: not a finevln training state"):
        train(load_experiment(TINY, [f"output_dir={run_copy}"]))
    assert not pwned.exists()


def test_an_old_pickled_state_is_refused_not_unpickled(finished_run, tmp_path, capsys):
    from finevln.cli import main

    run_copy, pwned = _plant(finished_run, tmp_path, "state_rank0.pt")
    with pytest.raises(FinevlnError, match="state_rank0.pt: a training state in the pickle format"):
        train(load_experiment(TINY, [f"output_dir={run_copy}"]))
    assert main(["train", str(TINY), f"output_dir={run_copy}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("finevln train: ") and "--no-resume" in err and "\n" not in err
    assert not pwned.exists()


def test_a_planted_sharded_metadata_pickle_is_refused_without_running(tmp_path):
    """train.strategy=fsdp: torch.distributed.checkpoint unpickles ``sharded/.metadata``;
    finevln reads it first with an unpickler that builds only checkpoint records."""
    import warnings

    import torch.distributed.checkpoint as dcp

    from finevln.train.checkpoint import SHARDED_DIR, check_sharded_metadata, consolidate_checkpoint

    model = torch.nn.Linear(3, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dcp.save({"model": model.state_dict(), "optim": {"param_groups": [{"lr": 0.1, "betas": (0.9, 0.95)}]}},
                 checkpoint_id=str(tmp_path / SHARDED_DIR), no_dist=True)
    check_sharded_metadata(tmp_path / SHARDED_DIR)
    assert torch.equal(load_state_dict_of(consolidate_checkpoint(tmp_path))["weight"], model.weight.detach())
    pwned = tmp_path / "pwned"
    (tmp_path / SHARDED_DIR / ".metadata").write_bytes(pickle.dumps(Payload(pwned)))  # what dcp.load unpickles
    with pytest.raises(FinevlnError, match=r"\.metadata: not the metadata of a sharded checkpoint"):
        consolidate_checkpoint(tmp_path)
    assert not pwned.exists()


def load_state_dict_of(path):
    from safetensors.torch import load_file

    return load_file(str(path))
