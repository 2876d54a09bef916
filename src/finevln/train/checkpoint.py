"""Checkpoints: model weights as safetensors, optimizer + schedule + RNG + data position,
the resolved config and the git SHA; written atomically. Nothing is pickled: the per-rank
state is a safetensors file with its non-tensor part as JSON (``finevln.core.state``), so
resuming a run folder from someone else runs no code; a run folder with the older pickled
``state_rank<r>.pt`` is refused, not unpickled.

Layout: ``<run>/checkpoints/step_00000100/{model.safetensors, state_rank0.safetensors,
config.json, meta.json}`` and ``<run>/checkpoints/latest.json`` pointing at the newest complete one. Each
file is written atomically and the pointer last, so a run killed mid-save resumes from the
previous checkpoint; older ones beyond ``keep`` are removed only after the pointer moved.

``train.strategy=fsdp`` adds ``sharded/``: every rank's shards of the model and the optimizer
(torch.distributed.checkpoint, written to ``.sharded.partial`` and renamed), which resume reads;
``state_rank<r>.safetensors`` then holds the scheduler, RNG and step only. ``model.safetensors`` (the full
weights, gathered onto rank 0) is written at the last step, so eval and export read an fsdp run
like any other; ``consolidate_checkpoint`` writes it for an earlier checkpoint, in one process.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from finevln.core.config import to_dict
from finevln.core.errors import FinevlnError
from finevln.core.io import atomic_path, atomic_write_json, read_json
from finevln.core.state import load_state, save_state

MODEL_FILE = "model.safetensors"
SHARDED_DIR = "sharded"  # torch.distributed.checkpoint of the model and optimizer (train.strategy=fsdp)
CONFIG_FILE = "config.json"
META_FILE = "meta.json"
LATEST = "latest.json"


def git_sha() -> str:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        sha = out.stdout.strip()
        if out.returncode != 0 or not sha:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def save_model_weights(model: torch.nn.Module, path: Path, state: dict[str, torch.Tensor] | None = None) -> None:
    from safetensors.torch import save_file

    state = {k: v.detach().cpu().contiguous() for k, v in (model.state_dict() if state is None else state).items()}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp))


def save_sharded_state(directory: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, *, rank: int,
                       barrier: Callable[[], None]) -> None:
    """Every rank: its shards of ``model`` (FSDP) and ``optimizer`` into ``directory``, written to
    a temporary sibling that rank 0 renames once every rank finished."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_state_dict

    tmp = directory.parent / f".{directory.name}.partial"
    if rank == 0:  # a dead writer's leftover
        shutil.rmtree(tmp, ignore_errors=True)
    barrier()
    model_state, optim_state = get_state_dict(model, optimizer)
    dcp.save({"model": model_state, "optim": optim_state}, checkpoint_id=str(tmp))
    barrier()
    if rank == 0:
        shutil.rmtree(directory, ignore_errors=True)  # the same step written again after a resume
        os.replace(tmp, directory)


def check_sharded_metadata(directory: Path) -> None:
    """Refuse a sharded checkpoint whose metadata pickle names anything but the plain records
    torch.distributed.checkpoint writes (``dcp.load`` unpickles it with no restriction): read
    here first by an unpickler that can build only those, so a planted payload never runs."""
    import pickle

    import torch.distributed.checkpoint.filesystem as dcp_fs
    import torch.distributed.checkpoint.metadata as dcp_meta

    allowed = {(dcp_fs.__name__, "_StorageInfo"), ("torch", "Size"), ("torch.serialization", "_get_layout"),
               ("pathlib", "PosixPath"), ("pathlib", "WindowsPath"), ("collections", "OrderedDict")}

    class Restricted(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            value = getattr(dcp_meta, name, None) if module == dcp_meta.__name__ else None
            dtype = module == "torch" and isinstance(getattr(torch, name, None), torch.dtype)
            if (module, name) in allowed or dtype or isinstance(value, type):
                return super().find_class(module, name)
            raise pickle.UnpicklingError(f"{module}.{name} is not part of a checkpoint's metadata")

    for file in [directory / ".metadata", *sorted(directory.glob("__*.metadata"))]:
        try:
            with open(file, "rb") as f:
                Restricted(f).load()
        except FileNotFoundError:
            raise FileNotFoundError(f"{file}: no sharded checkpoint (train.strategy=fsdp) here") from None
        except Exception as e:  # a bad pickle raises many types
            raise FinevlnError(f"{file}: not the metadata of a sharded checkpoint, refused without loading it "
                               f"({type(e).__name__}: {e})") from e


def load_sharded_state(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> None:
    """Every rank: the sharded model and optimizer of checkpoint ``path`` (any number of ranks
    may read it; the RNG and data position in ``state_rank<r>.safetensors`` need the same number)."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_state_dict, set_state_dict

    directory = path / SHARDED_DIR
    check_sharded_metadata(directory)
    model_state, optim_state = get_state_dict(model, optimizer)
    dcp.load({"model": model_state, "optim": optim_state}, checkpoint_id=str(directory))
    set_state_dict(model, optimizer, model_state_dict=model_state, optim_state_dict=optim_state)


def full_model_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Every rank (a collective): the full weights of a sharded model, on rank 0's CPU (other
    ranks get an empty dict); the keys are the unsharded model's state_dict keys."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def consolidate_checkpoint(path: str | Path) -> Path:
    """Write ``model.safetensors`` of a sharded (fsdp) checkpoint from its ``sharded/`` shards, in
    one process without a process group; returns the file. Eval and export then read it."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.metadata import TensorStorageMetadata

    path = Path(path)
    check_sharded_metadata(path / SHARDED_DIR)
    reader = dcp.FileSystemReader(str(path / SHARDED_DIR))
    entries = reader.read_metadata().state_dict_metadata
    state = {key[len("model."):]: torch.empty(m.size, dtype=m.properties.dtype) for key, m in entries.items()
             if key.startswith("model.") and isinstance(m, TensorStorageMetadata)}
    with warnings.catch_warnings():  # "assuming the intent is to load in a single process": it is
        warnings.filterwarnings("ignore", message=".*single process")
        dcp.load({"model": state}, storage_reader=reader, no_dist=True)
    save_model_weights(torch.nn.Module(), path / MODEL_FILE, state)
    return path / MODEL_FILE


def save_checkpoint(run_dir: str | Path, step: int, model: torch.nn.Module, cfg: Any, *,
                    rank_state: dict[str, Any], rank: int = 0, world_size: int = 1,
                    meta: dict[str, Any] | None = None, keep: int = 2,
                    barrier: Callable[[], None] = lambda: None,
                    sharded_optimizer: torch.optim.Optimizer | None = None, full_weights: bool = True,
                    protect: tuple[int, ...] = ()) -> Path:
    """Call on every rank. Each rank writes its own state (optimizer, scheduler, RNG, data
    position); after a barrier rank 0 writes the model, config, meta and finally the pointer.

    ``sharded_optimizer`` (train.strategy=fsdp; ``model`` is sharded): every rank also writes its
    shards of the model and of this optimizer to ``sharded/``; ``full_weights`` then says whether
    the full model is gathered onto rank 0 and written as model.safetensors too. The checkpoints
    of the steps in ``protect`` (``train.keep_steps``) are never rotated away."""
    root = checkpoint_dir(run_dir)
    path = root / f"step_{step:08d}"
    path.mkdir(parents=True, exist_ok=True)
    save_state(path / state_file(rank), rank_state)
    sharded = sharded_optimizer is not None
    if sharded:
        save_sharded_state(path / SHARDED_DIR, model, sharded_optimizer, rank=rank, barrier=barrier)
    full = full_model_state(model) if sharded and full_weights else None  # every rank: a collective
    barrier()
    if rank == 0:
        if full_weights:
            save_model_weights(model, path / MODEL_FILE, full)
        atomic_write_json(path / CONFIG_FILE, to_dict(cfg))
        atomic_write_json(path / META_FILE, {**(meta or {}), "step": step, "git_sha": git_sha(),
                                             "world_size": world_size, "sharded": sharded,
                                             "full_weights": full_weights})
        atomic_write_json(root / LATEST, {"step": step, "path": path.name})
        kept = {f"step_{k:08d}" for k in protect}
        finished = sorted(p for p in root.glob("step_*") if p.is_dir() and p != path and p.name not in kept)
        for old in finished[: max(0, len(finished) - (keep - 1))]:
            shutil.rmtree(old, ignore_errors=True)
    barrier()
    return path


def code_change(ckpt: Path) -> dict[str, str] | None:
    """``{checkpoint_git_sha, git_sha}`` when checkpoint ``ckpt`` was written at another commit
    than the code now running (a ``-dirty`` suffix counts as different); None when they agree or
    either is unknown. Resuming stays allowed (a fix may be exactly what the resume is for)."""
    meta = read_json(ckpt / META_FILE) if (ckpt / META_FILE).is_file() else {}
    then, now = str(meta.get("git_sha", "unknown")), git_sha()
    if "unknown" in (then, now) or then == now:  # (the same sha, both dirty: cannot tell, not reported)
        return None
    return {"checkpoint_git_sha": then, "git_sha": now}


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    pointer = checkpoint_dir(run_dir) / LATEST
    if not pointer.is_file():
        return None
    path = checkpoint_dir(run_dir) / read_json(pointer)["path"]
    for name in (CONFIG_FILE, META_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path / name}: missing from the checkpoint that {pointer} points at")
    # what resume reads: the sharded model and optimizer (fsdp) or the full weights
    weights = f"{SHARDED_DIR}/.metadata" if read_json(path / META_FILE).get("sharded") else MODEL_FILE
    if not (path / weights).is_file():
        raise FileNotFoundError(f"{path / weights}: missing from the checkpoint that {pointer} points at")
    return path


def _sharded_only(path: Path) -> FileNotFoundError:
    return FileNotFoundError(
        f"{path}: a sharded checkpoint (train.strategy=fsdp) without the full weights {MODEL_FILE}, which an fsdp "
        "run writes at its last step; write them with python -c \"from finevln.train.checkpoint import "
        f"consolidate_checkpoint; consolidate_checkpoint('{path}')\"")


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory, or a run directory (its latest checkpoint), that holds the full
    weights (``model.safetensors``: what eval and export read)."""
    path = Path(path)
    if (path / MODEL_FILE).is_file():
        return path
    if (path / SHARDED_DIR).is_dir():
        raise _sharded_only(path)
    latest = latest_checkpoint(path)
    if latest is None:
        raise FileNotFoundError(f"{path}: neither a checkpoint (no {MODEL_FILE}) nor a run directory with "
                                f"checkpoints/{LATEST}")
    if not (latest / MODEL_FILE).is_file():
        raise _sharded_only(latest)
    return latest


def load_model_weights(model: torch.nn.Module, path: Path) -> None:
    from safetensors.torch import load_file

    state = load_file(str(path / MODEL_FILE))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path / MODEL_FILE}: does not fit the model built from its config "
                         f"(missing {list(missing)[:8]}, unexpected {list(unexpected)[:8]})")


def state_file(rank: int) -> str:
    return f"state_rank{rank}.safetensors"


def load_rank_state(path: Path, rank: int) -> dict[str, Any]:
    """One rank's optimizer, scheduler, RNG and step (tensors on the CPU)."""
    file = path / state_file(rank)
    if not file.is_file():
        pickled = path / f"state_rank{rank}.pt"
        if pickled.is_file():
            raise FinevlnError(f"{pickled}: a training state in the pickle format of older finevln versions, which is not "
                               "loaded (unpickling can run code); this run cannot resume: train into another output_dir "
                               "or pass --no-resume")
        world = json.loads((path / META_FILE).read_text()).get("world_size")
        raise FileNotFoundError(f"{file}: missing; the checkpoint was written by {world} rank(s), resume with the same "
                                "number of processes")
    return load_state(file)
