"""Reading an exported policy folder (``finevln export``; the writer is ``finevln.serve.export``).

The folder is self-contained: inference weights (``model.safetensors``: the backbone plus FINE's
``export_for_inference()`` part, no SGAD, no P_imp, no target projection), the resolved
config, the training metadata, the serving facts (``policy.json``: action space, image size,
intrinsics, parser identity, detector settings for l_t), the cached landmark parses, the
normalisation statistics, the frozen vision tower and a model card. ``manifest.json`` records
the size and SHA-256 of every other file; loading refuses a folder that does not match it.
The reader lives here, below ``serve``, because ``finevln eval`` loads exports too.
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


def load_export_policy(path: str | Path) -> tuple[Any, Any, Any, dict[str, Any], dict[str, Any]]:
    """(policy with FINE's inference part, config, dims, meta, policy.json) of a verified folder."""
    from safetensors.torch import load_file

    from finevln.core.batch import DataDims
    from finevln.core.config import from_dict
    from finevln.train.config import ExperimentConfig
    from finevln.train.loop import make_policy

    path = Path(path)
    verify_export(path)
    cfg = from_dict(ExperimentConfig, json.loads((path / CONFIG).read_text()))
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
    return policy, cfg, dims, meta, json.loads((path / POLICY).read_text())
