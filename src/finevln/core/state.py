"""Training state without pickle: optimizer, scheduler, RNG and data position written as one
safetensors file, the tensors and arrays in its body and everything else as JSON in its
header, so loading a state someone else handed over runs no code.

The JSON mirrors the state's structure. Plain JSON values stay as they are; the rest is a
one-key object: ``{"$tensor": name}`` (a torch tensor in the body), ``{"$ndarray": name,
"dtype", "shape"}`` (a numpy array, its raw bytes in the body), ``{"$tuple": [...]}`` and
``{"$dict": [[key, value], ...]}`` (a dict whose keys are not all strings, e.g. an optimizer's
parameter ids). Floats survive exactly (JSON writes their shortest round-trip repr). Any other
type is refused when saving rather than pickled."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from finevln.core.io import atomic_path

STATE_KEY = "finevln_state"
_TAGS = ("$tensor", "$ndarray", "$tuple", "$dict")


def _encode(obj: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, torch.Tensor):
        name = str(len(tensors))
        tensors[name] = obj.detach().to("cpu", copy=True).contiguous()  # own storage: safetensors refuses shared
        return {"$tensor": name}
    if isinstance(obj, np.ndarray):
        name = str(len(tensors))
        tensors[name] = torch.from_numpy(np.frombuffer(np.ascontiguousarray(obj).tobytes(), np.uint8).copy())
        return {"$ndarray": name, "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, tuple):
        return {"$tuple": [_encode(v, tensors) for v in obj]}
    if isinstance(obj, list):
        return [_encode(v, tensors) for v in obj]
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj) and not any(k in _TAGS for k in obj):
            return {k: _encode(v, tensors) for k, v in obj.items()}
        return {"$dict": [[_encode(k, tensors), _encode(v, tensors)] for k, v in obj.items()]}
    raise TypeError(f"a training state cannot hold a {type(obj).__name__} (only tensors, arrays, numbers, "
                    "strings, None, lists, tuples and dicts)")


def _decode(obj: Any, f: Any) -> Any:
    if isinstance(obj, list):
        return [_decode(v, f) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "$tensor" in obj:
        return f.get_tensor(obj["$tensor"])
    if "$ndarray" in obj:
        raw = f.get_tensor(obj["$ndarray"]).numpy().tobytes()
        return np.frombuffer(raw, np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
    if "$tuple" in obj:
        return tuple(_decode(v, f) for v in obj["$tuple"])
    if "$dict" in obj:
        return {_decode(k, f): _decode(v, f) for k, v in obj["$dict"]}
    return {k: _decode(v, f) for k, v in obj.items()}


def save_state(path: str | Path, state: Any) -> None:
    """Write ``state`` (nested dicts, lists, tuples of tensors, numpy arrays and JSON values)
    to ``path`` atomically."""
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {}
    tree = _encode(state, tensors)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={STATE_KEY: json.dumps(tree)})


def load_state(path: str | Path) -> Any:
    """The state ``save_state`` wrote; ``ValueError`` naming the file for anything else."""
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(STATE_KEY)
            if raw is None:
                raise ValueError("no finevln state in its header")
            return _decode(json.loads(raw), f)
    except Exception as e:  # safetensors raises several types for a file that is not one of its own
        raise ValueError(f"{path}: not a finevln training state ({type(e).__name__}: {e})") from e
