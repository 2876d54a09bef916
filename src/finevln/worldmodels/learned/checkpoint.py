"""The learned world model's files: ``world_model.safetensors`` (weights) and
``world_model.json`` (what it was trained for and on), and the check that refuses a model
trained for another resolution or action space.

The JSON records ``image_hw`` (the frames' height and width), ``action_space`` (the discrete
action set: its size, names, forward step and turn angle), ``budget`` and the hash of the
episodes it saw, the network and training settings, and the SHA-256 of the weights (the
model's ``identity`` in the prepared store's manifest), which every load checks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from finevln.core.errors import IntegrityError
from finevln.core.io import file_mismatch, sha256_file
from finevln.core.actions import FORWARD_STEP_M, NUM_ACTIONS, TURN_STEP_DEG, Action
from finevln.core.config import from_dict, to_dict
from finevln.worldmodels.learned.model import NextFrameNet, WorldModelNetConfig

WEIGHTS = "world_model.safetensors"
META = "world_model.json"
FORMAT = "finevln-world-model/1"


def action_space() -> dict[str, Any]:
    """The discrete action set the demonstrations use (VLN-CE's)."""
    return {"num_actions": NUM_ACTIONS, "names": [a.name for a in Action], "forward_step_m": FORWARD_STEP_M,
            "turn_step_deg": TURN_STEP_DEG}


def check_compatible(meta: dict[str, Any], image_hw: tuple[int, int] | None, source: str,
                     actions: dict[str, Any] | None = None) -> None:
    """Refuse a checkpoint trained for another resolution or action space, naming the fields."""
    want = {"action_space": actions or action_space()}
    if image_hw is not None:
        want["image_hw"] = [int(image_hw[0]), int(image_hw[1])]
    diffs = []
    for key, value in want.items():
        have = meta.get(key)
        if key == "action_space" and isinstance(have, dict):
            for sub in sorted(set(value) | set(have)):
                if have.get(sub) != value.get(sub):
                    diffs.append(f"action_space.{sub}: checkpoint {have.get(sub)!r}, needed {value.get(sub)!r}")
        elif have != value:
            diffs.append(f"{key}: checkpoint {have!r}, needed {value!r}")
    if diffs:
        raise ValueError(f"{source}: this world model was trained for other inputs ({'; '.join(diffs)}); "
                         "train one for these demonstrations with `finevln train-world-model`")


def save_model(directory: str | Path, net: NextFrameNet, meta: dict[str, Any]) -> dict[str, Any]:
    """Write weights + metadata atomically (weights first; the JSON names their hash)."""
    from safetensors.torch import save_file

    from finevln.core.io import atomic_write_json

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / (WEIGHTS + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}, str(tmp))
    digest = sha256_file(tmp)  # of the bytes this process wrote, before they are in place
    tmp.replace(directory / WEIGHTS)
    meta = dict(meta, format=FORMAT, net=to_dict(net.cfg), image_hw=list(net.cfg.image_hw), weights_sha256=digest)
    atomic_write_json(directory / META, meta)
    return meta


def verified(path: Path, sha256: str | None, record: str) -> Path:
    """``path`` if it matches the SHA-256 that ``record`` holds for it (hashed once per
    process), else ``IntegrityError`` naming it."""
    problem = file_mismatch(path, {"sha256": sha256}, record)
    if problem:
        raise IntegrityError(f"{path}: {problem}; train the world model again with `finevln train-world-model` "
                             f"(into another --out, or delete {path.parent})")
    return path


def read_meta(directory: str | Path) -> dict[str, Any]:
    directory = Path(directory)
    meta_path, weights = directory / META, directory / WEIGHTS
    for p in (meta_path, weights):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: missing; train a world model with `finevln train-world-model --data DATA "
                                    "--budget D70 --out DIR` and pass that DIR")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT or "net" not in meta:
        raise ValueError(f"{meta_path}: not a world model written by finevln train-world-model")
    return meta


def load_model(directory: str | Path, image_hw: tuple[int, int] | None = None) -> tuple[NextFrameNet, dict[str, Any]]:
    """The frozen network and its metadata; refused if trained for another resolution / action space."""
    from safetensors.torch import load_file

    directory = Path(directory)
    meta = read_meta(directory)
    check_compatible(meta, image_hw, str(directory))
    cfg = from_dict(WorldModelNetConfig, meta["net"], "world_model.net")
    net = NextFrameNet(cfg)
    state = load_file(str(verified(directory / WEIGHTS, meta.get("weights_sha256"), META)))
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{directory / WEIGHTS}: does not match {META} (missing {missing}, unexpected {unexpected})")
    net.requires_grad_(False).eval()
    return net, meta


def frames_to_tensor(rgb: Any) -> torch.Tensor:
    """uint8 ``(..., H, W, 3)`` -> float ``(..., 3, H, W)`` in [0, 1]."""
    x = torch.as_tensor(rgb)
    return x.movedim(-1, -3).float().div_(255.0)


def tensor_to_frames(x: torch.Tensor) -> Any:
    """float ``(..., 3, H, W)`` in [0, 1] -> uint8 ``(..., H, W, 3)`` numpy (round to nearest)."""
    return x.clamp(0, 1).mul(255.0).round_().to(torch.uint8).movedim(-3, -1).cpu().numpy()
