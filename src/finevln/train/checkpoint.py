"""Checkpoints: model weights as safetensors, optimizer + schedule + RNG + data position,
the resolved config and the git SHA; written atomically.

Layout: ``<run>/checkpoints/step_00000100/{model.safetensors, state_rank0.pt, config.json,
meta.json}`` and ``<run>/checkpoints/latest.json`` pointing at the newest complete one. Each
file is written atomically and the pointer last, so a run killed mid-save resumes from the
previous checkpoint; older ones beyond ``keep`` are removed only after the pointer moved.
"""

from __future__ import annotations

import json
import random
import shutil
import subprocess
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from finevln.core.config import to_dict
from finevln.core.io import atomic_path, atomic_write_json, read_json

MODEL_FILE = "model.safetensors"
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


def save_model_weights(model: torch.nn.Module, path: Path) -> None:
    from safetensors.torch import save_file

    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp))


def save_checkpoint(run_dir: str | Path, step: int, model: torch.nn.Module, cfg: Any, *,
                    rank_state: dict[str, Any], rank: int = 0, world_size: int = 1,
                    meta: dict[str, Any] | None = None, keep: int = 2,
                    barrier: Callable[[], None] = lambda: None) -> Path:
    """Call on every rank. Each rank writes its own state (optimizer, scheduler, RNG, data
    position); after a barrier rank 0 writes the model, config, meta and finally the pointer."""
    root = checkpoint_dir(run_dir)
    path = root / f"step_{step:08d}"
    path.mkdir(parents=True, exist_ok=True)
    with atomic_path(path / f"state_rank{rank}.pt") as tmp:
        torch.save(rank_state, tmp)
    barrier()
    if rank == 0:
        save_model_weights(model, path / MODEL_FILE)
        atomic_write_json(path / CONFIG_FILE, to_dict(cfg))
        atomic_write_json(path / META_FILE, {**(meta or {}), "step": step, "git_sha": git_sha(),
                                             "world_size": world_size})
        atomic_write_json(root / LATEST, {"step": step, "path": path.name})
        finished = sorted(p for p in root.glob("step_*") if p.is_dir() and p != path)
        for old in finished[: max(0, len(finished) - (keep - 1))]:
            shutil.rmtree(old, ignore_errors=True)
    barrier()
    return path


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    pointer = checkpoint_dir(run_dir) / LATEST
    if not pointer.is_file():
        return None
    path = checkpoint_dir(run_dir) / read_json(pointer)["path"]
    for name in (MODEL_FILE, CONFIG_FILE, META_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path / name}: missing from the checkpoint that {pointer} points at")
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint directory, or a run directory (its latest checkpoint)."""
    path = Path(path)
    if (path / MODEL_FILE).is_file():
        return path
    latest = latest_checkpoint(path)
    if latest is None:
        raise FileNotFoundError(f"{path}: neither a checkpoint (no {MODEL_FILE}) nor a run directory with "
                                f"checkpoints/{LATEST}")
    return latest


def load_model_weights(model: torch.nn.Module, path: Path) -> None:
    from safetensors.torch import load_file

    state = load_file(str(path / MODEL_FILE))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path / MODEL_FILE}: does not fit the model built from its config "
                         f"(missing {list(missing)[:8]}, unexpected {list(unexpected)[:8]})")


def load_rank_state(path: Path, rank: int) -> dict[str, Any]:
    file = path / f"state_rank{rank}.pt"
    if not file.is_file():
        world = json.loads((path / META_FILE).read_text()).get("world_size")
        raise FileNotFoundError(f"{file}: missing; the checkpoint was written by {world} rank(s), resume with the same "
                                "number of processes")
    return torch.load(file, map_location="cpu", weights_only=False)
