"""Reading an exported policy folder (``finevln export``; the writer is ``finevln.serve.export``).

The folder is self-contained: inference weights (``model.safetensors``: the backbone plus FINE's
``export_for_inference()`` part, no SGAD, no P_imp, no target projection), the resolved
config, the training metadata, the serving facts (``policy.json``: action space, image size,
intrinsics, parser identity, detector settings for l_t), the cached landmark parses, the
normalisation statistics, the frozen vision tower and a model card. ``manifest.json`` records
the size and SHA-256 of every other file; loading refuses a folder that does not match it.
The reader lives here, below ``serve``, because ``finevln eval`` loads exports too.

A Qwen2.5-VL policy's frame features are its model directory's own frozen vision encoder, which
is not copied (gigabytes, and the same for every run of that model): there is no
``vision_tower/``, and ``policy.json``'s ``frame_encoder`` names the directory it was trained
with and its identities (tokenizer; vision weights' SHA-256 and resize). Loading needs that
directory on this machine (``model_dir=``, ``--model-dir``; default the recorded path), refuses
clearly when it is missing and checks the identities (``finevln.eval.agent``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

EXPORT_FORMAT = "finevln-export/1"
MANIFEST = "manifest.json"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
META = "meta.json"
POLICY = "policy.json"
PARSES = "parses.jsonl"
STATISTICS = "statistics.json"
TOWER_DIR = "vision_tower"
CARD = "README.md"


def is_export(path: str | Path) -> bool:
    p = Path(path) / MANIFEST
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("format") == EXPORT_FORMAT
    except (ValueError, AttributeError):
        return False


def verify_export(path: str | Path) -> dict[str, Any]:
    """The manifest, after checking every file against it; ``ValueError`` naming each mismatch."""
    from finevln.core.io import manifest_mismatches

    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path / MANIFEST}: unreadable ({e}); not an exported policy") from None
    if manifest.get("format") != EXPORT_FORMAT:
        raise ValueError(f"{path / MANIFEST}: format {manifest.get('format')!r}, expected {EXPORT_FORMAT!r}")
    problems = manifest_mismatches(path, manifest.get("files", {}), exclude=(MANIFEST,))
    if problems:
        shown = "; ".join(problems[:8]) + (f"; and {len(problems) - 8} more" if len(problems) > 8 else "")
        raise ValueError(f"{path}: refused, its files do not match {MANIFEST} ({shown}); re-export it with "
                         "`finevln export RUN --out DIR`")
    return manifest


def model_dir_section(cfg: Any) -> str | None:
    """The ``backbone`` section whose ``model_dir`` the run's backbone is built from ("qwen" for the
    Qwen2.5-VL backbones, "navila" for NaVILA's checkpoint folder), or None (the embedded policies)."""
    from finevln.backbones import BACKBONES
    from finevln.backbones.lm_adapter import LMAdapter

    cls = BACKBONES[cfg.backbone.name]
    return cls.config_field.split(".")[1] if issubclass(cls, LMAdapter) else None


def with_model_dir(cfg: Any, model_dir: str | Path | None) -> Any:
    """``cfg`` with ``backbone.<section>.model_dir`` replaced (``--model-dir``: where the model
    directory a run was trained with lives on this machine); ``None`` keeps the run's own."""
    if not model_dir:
        return cfg
    from dataclasses import replace

    section = model_dir_section(cfg)
    if section is None:
        raise ValueError(f"--model-dir is for the Qwen2.5-VL and NaVILA backbones; backbone.name={cfg.backbone.name} "
                         "reads no model directory")
    updated = replace(getattr(cfg.backbone, section), model_dir=str(model_dir))
    return replace(cfg, backbone=replace(cfg.backbone, **{section: updated}))


def uses_model_dir(cfg: Any) -> bool:
    """Whether the run's backbone is built from a model directory (``backbone.qwen.model_dir`` or
    ``backbone.navila.model_dir``)."""
    return model_dir_section(cfg) is not None


def require_model_dir(cfg: Any, where: str | Path, identity: str | None = None, *, exported: bool = False) -> None:
    """A Qwen2.5-VL or NaVILA policy is built from its model directory (the language model's
    architecture, the tokenizer, the frozen vision encoder of its frame features): refuse clearly
    when it is not here."""
    section = model_dir_section(cfg)
    if section is None:
        return
    model_dir = getattr(cfg.backbone, section).model_dir
    if model_dir and Path(model_dir).is_dir():
        return
    what = f" (vision encoder {identity})" if identity else ""
    copied = ", which an export does not copy" if exported else ""
    raise FileNotFoundError(
        f"{where}: this {cfg.backbone.name} policy computes its frame features with the frozen vision encoder of the "
        f"model directory it was trained with{what}{copied}; backbone.{section}.model_dir={model_dir!r} is not "
        "a directory on this machine: pass --model-dir DIR (finevln eval / serve / export; model_dir= in Python)")


def load_export_policy(path: str | Path, model_dir: str | Path | None = None
                       ) -> tuple[Any, Any, Any, dict[str, Any], dict[str, Any]]:
    """(policy with FINE's inference part, config, dims, meta, policy.json) of a verified folder.
    ``model_dir``: a Qwen2.5-VL policy's model directory on this machine (default the recorded one)."""
    from safetensors.torch import load_file

    from finevln.core.batch import DataDims
    from finevln.train.config import load_saved_experiment
    from finevln.train.loop import make_policy

    path = Path(path)
    verify_export(path)
    served = json.loads((path / POLICY).read_text())
    cfg = with_model_dir(load_saved_experiment(path / CONFIG), model_dir)
    require_model_dir(cfg, path, (served.get("frame_encoder") or {}).get("f_enc"), exported=True)
    meta = json.loads((path / META).read_text())
    d = dict(meta["dims"])
    d["grid_hw"] = tuple(d["grid_hw"])
    dims = DataDims(**d)
    policy = make_policy(cfg, dims)
    if policy.fine is not None:
        policy.fine = policy.fine.export_for_inference()  # the module shape the weights were exported from
    missing, unexpected = policy.load_state_dict(load_file(str(path / WEIGHTS)), strict=False)
    if missing or unexpected:
        raise ValueError(f"{path / WEIGHTS}: does not fit the model built from {CONFIG} "
                         f"(missing {list(missing)[:8]}, unexpected {list(unexpected)[:8]})")
    return policy, cfg, dims, meta, served
