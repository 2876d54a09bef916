"""Reading a Hugging Face model folder's safetensors weights (one file, or an index and its shards)
and the identity of a set of tensors; shared by the Qwen2.5-VL and NaVILA loaders."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable

import torch

WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json")


def weight_files(folder: Path, wanted: Callable[[str], bool] = lambda name: True) -> list[Path]:
    """``model.safetensors``, or the shards of ``model.safetensors.index.json`` that hold a tensor
    ``wanted`` accepts; a missing shard is named."""
    if (folder / "model.safetensors").is_file():
        return [folder / "model.safetensors"]
    index = json.loads((folder / "model.safetensors.index.json").read_text())["weight_map"]
    files = sorted({folder / f for k, f in index.items() if wanted(k)})
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"{folder}: missing {missing[0]} (a weight shard named in model.safetensors.index.json)")
    return files


def read_tensors(files: list[Path], rename: Callable[[str], str | None] = lambda name: name) -> dict[str, torch.Tensor]:
    """Every tensor of ``files`` under ``rename(name)`` (None = skip it)."""
    from safetensors import safe_open

    state = {}
    for f in files:
        with safe_open(str(f), framework="pt") as sf:
            for k in sf.keys():
                new = rename(k)
                if new is not None:
                    state[new] = sf.get_tensor(k)
    return state


def state_identity(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 (16 hex) of the tensors in name order: name, dtype, shape, bytes."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    return h.hexdigest()[:16]
