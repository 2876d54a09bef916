"""Weights the project trains itself for its embedded default, shipped inside the package.

``finevln demo`` on a fresh machine would spend most of its first minutes pretraining the frozen
vision tower and the backbone's small VLM, both of which depend only on the procedural training
houses and their configs (never on demonstrations). The package ships those artefacts under
``finevln/resources/weights/<kind>-<key>/``, where ``<key>`` is exactly the cache key the
building code computes (the tower's data hash, the pretrained VLM's directory key). A cache miss
looks for a shipped artefact with the same key before building; a changed config or other
houses give another key, find nothing shipped and build as before, so stale weights are never
served. Each shipped folder holds ``shipped.json``: the command that made it and the SHA-256 of
every file, checked before anything is copied.

``scripts/ship_default_weights.sh`` rebuilds them (``finevln pretrain-vision --force`` and
``finevln pretrain-vlm --force`` on ``data/embedded``) and says whether the rebuild is bit for
bit the shipped one.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Callable

from finevln.core.io import atomic_path, atomic_write_json, file_manifest, manifest_mismatches, read_json

SHIPPED_ROOT = Path(__file__).resolve().parents[1] / "resources" / "weights"
SHIPPED_META = "shipped.json"
# FINEVLN_NO_SHIPPED=1 makes every cache miss build (a maintainer checking that a rebuild
# reproduces the shipped files, or a user who wants to see the pretraining run)
NO_SHIPPED_ENV = "FINEVLN_NO_SHIPPED"


class ShippedWeightsError(RuntimeError):
    """A shipped artefact does not match its own ``shipped.json`` (a damaged installation)."""


def shipped_dir(kind: str, key: str) -> Path | None:
    """The shipped folder of ``kind`` (``vision_tower``, ``pretrained_vlm``) with cache key
    ``key``, or None where none is shipped (or shipping is turned off)."""
    if os.environ.get(NO_SHIPPED_ENV, "").strip() not in ("", "0"):
        return None
    d = SHIPPED_ROOT / f"{kind}-{key}"
    return d if (d / SHIPPED_META).is_file() else None


def install_shipped(kind: str, key: str, dest: str | Path, log: Callable[[str], None] = print) -> bool:
    """Copy the shipped ``kind``/``key`` files into ``dest`` (created; files already there with
    the same names are replaced), verified against ``shipped.json`` first. Files are copied
    under temporary names and renamed, the metadata file named last in ``shipped.json``'s
    ``order`` going last, so an interrupted copy never leaves a folder that reads as complete.
    Returns False where nothing is shipped for that key."""
    src = shipped_dir(kind, key)
    if src is None:
        return False
    meta = read_json(src / SHIPPED_META)
    problems = manifest_mismatches(src, meta["files"], exclude=(SHIPPED_META,))
    if problems:
        raise ShippedWeightsError(f"{src}: shipped {kind} does not match {SHIPPED_META} ({'; '.join(problems[:3])}); "
                                  "reinstall finevln, or set FINEVLN_NO_SHIPPED=1 to build it instead")
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for rel in meta.get("order") or sorted(meta["files"]):
        with atomic_path(dest / rel) as tmp:
            shutil.copyfile(src / rel, tmp)
    log(f"{kind}: shipped with finevln (key {key}), copied to {dest}; FINEVLN_NO_SHIPPED=1 rebuilds it")
    return True


def ship(kind: str, key: str, src: str | Path, order: list[str], made_by: str, extra: dict[str, Any] | None = None,
         root: str | Path | None = None) -> Path:
    """Write ``src``'s files ``order`` (the metadata file last) as the shipped ``kind``/``key``
    under ``root`` (default: the package's own folder); replaces what was shipped under that key.
    Returns the folder."""
    out = Path(root or SHIPPED_ROOT) / f"{kind}-{key}"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for rel in order:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(src) / rel, out / rel)
    atomic_write_json(out / SHIPPED_META, {"kind": kind, "key": key, "made_by": made_by, "order": list(order),
                                           "files": file_manifest(out, exclude=(SHIPPED_META,)), **(extra or {})})
    return out


def shipped_keys(kind: str) -> list[str]:
    """The keys shipped for ``kind``."""
    if not SHIPPED_ROOT.is_dir():
        return []
    return sorted(p.name[len(kind) + 1:] for p in SHIPPED_ROOT.glob(f"{kind}-*") if (p / SHIPPED_META).is_file())
