"""Where Habitat's scenes are and which episodes can run: scene paths, missing scenes, the
dataset version (pure Python; no habitat-sim).

VLN-CE's episodes name scenes as ``mp3d/<scan>/<scan>.glb`` relative to habitat's
``data/scene_datasets/`` (a leading ``data/scene_datasets/`` is stripped, as VLN-CE's loader
does). ``--scenes DIR`` is that directory; DIR may also be the ``mp3d`` folder itself.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Iterable

from finevln.datasets.vlnce import dataset_version, read_split

DEFAULT_SCENE_PATH_PREFIX = "data/scene_datasets/"


def scene_name(scene_id: str) -> str:
    """``17DRP5sb8fy`` for ``mp3d/17DRP5sb8fy/17DRP5sb8fy.glb`` (VLN-CE's ``_scene_from_episode``)."""
    return Path(str(scene_id)).stem


def scene_candidates(scenes_dir: str | Path, scene_id: str) -> list[Path]:
    sid = str(scene_id)
    if sid.startswith(DEFAULT_SCENE_PATH_PREFIX):
        sid = sid[len(DEFAULT_SCENE_PATH_PREFIX):]
    root = Path(scenes_dir)
    rel = Path(sid)
    out = [rel if rel.is_absolute() else root / rel]
    if len(rel.parts) > 1 and not rel.is_absolute():
        out.append(root / Path(*rel.parts[1:]))  # DIR is the dataset folder (mp3d/) itself
    return out


def resolve_scene(scenes_dir: str | Path, scene_id: str) -> Path:
    """The scene file of ``scene_id`` under ``scenes_dir``; an error names the file it expected."""
    candidates = scene_candidates(scenes_dir, scene_id)
    for p in candidates:
        if p.is_file():
            return p
    raise FileNotFoundError(f"scene {scene_id!r}: scene file {candidates[0]} does not exist"
                            + (f" (nor {', '.join(map(str, candidates[1:]))})" if len(candidates) > 1 else "")
                            + "; download the Matterport3D scenes for Habitat (docs/habitat.md)")


def missing_scenes(episodes: Iterable, scenes_dir: str | Path) -> Counter:
    """Scene id -> number of episodes, for every scene not under ``scenes_dir``."""
    counts = Counter(str(e.scene_id) for e in episodes)
    return Counter({s: n for s, n in counts.items() if not any(p.is_file() for p in scene_candidates(scenes_dir, s))})


def check_scenes(episodes: Iterable, scenes_dir: str | Path, show: int = 10) -> None:
    """Raise, listing and counting them, when episodes reference scenes not under ``scenes_dir``."""
    episodes = list(episodes)
    if not Path(scenes_dir).is_dir():
        raise FileNotFoundError(f"scenes directory {scenes_dir} does not exist")
    missing = missing_scenes(episodes, scenes_dir)
    if missing:
        n_eps = sum(missing.values())
        listed = ", ".join(f"{s} ({n} episodes)" for s, n in sorted(missing.items())[:show])
        more = f", and {len(missing) - show} more" if len(missing) > show else ""
        raise FileNotFoundError(f"{n_eps} of {len(episodes)} episodes reference {len(missing)} scene(s) not under "
                                f"{scenes_dir}: {listed}{more}")


def check_dataset_version(episodes_dir: str | Path, expected: str, split: str | None = None) -> None:
    """Refuse episodes whose VLN-CE directory names another family or version than
    ``expected`` (e.g. ``R2R_VLNCE_v1-2`` or ``RxR_VLNCE_v0`` given to the R2R-CE task, which
    expects ``R2R_VLNCE_v1-3``), and R2R-CE files handed to RxR-CE or the reverse (RxR
    instructions carry a ``language``). Directories that name no version pass the first check."""
    found = dataset_version(episodes_dir)
    want = expected.split("_v", 1)
    if found is not None and expected and f"{found[0]}_{found[1]}" != expected:
        raise ValueError(f"{episodes_dir}: episodes are {found[0]}_{found[1]}, this task expects {expected} "
                         f"(pass dataset_version={found[0]}_{found[1]} to use them anyway, or --task "
                         f"{'rxr' if found[0] == 'RxR_VLNCE' else 'r2r'} if that is the benchmark)")
    if split is None:
        return
    records, _, path = read_split(Path(episodes_dir), split)
    if not records:
        return
    instr = records[0].get("instruction")
    is_rxr = isinstance(instr, dict) and "language" in instr
    if want[0] == "R2R_VLNCE" and is_rxr:
        raise ValueError(f"{path}: RxR-CE episodes (instructions with a language) given to the R2R-CE task; use --task rxr")
    if want[0] == "RxR_VLNCE" and not is_rxr:
        raise ValueError(f"{path}: episodes without an instruction language are not RxR-CE; use --task r2r")
