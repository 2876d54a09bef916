"""VLN-CE episode files (docs/formats.md): ``{split}.json.gz`` = ``{"episodes": [...],
"instruction_vocab": {"word_list": [...]}}`` and ``{split}_gt.json.gz`` = ``{episode_id:
{"locations": [[x, y, z], ...], "actions": [...], ...}}``.

Three directory layouts (``locate_split``):

- finevln: ``<root>/episodes/{split}.json.gz`` (what ``finevln generate`` / ``collect`` write);
- VLN-CE R2R-CE (``R2R_VLNCE_v1-3_preprocessed``): ``<root>/{split}/{split}.json.gz``;
- VLN-CE RxR-CE (``RxR_VLNCE_v0``): ``<root>/{split}/{split}_{role}.json.gz``, role ``guide``
  or ``follower``, no vocab; finevln names such a split ``{split}_{role}`` (the file stem),
  e.g. ``val_unseen_guide``. RxR instructions carry ``language`` (en-US, en-IN, hi-IN, te-IN),
  kept on ``Episode.language``; the text is read as UTF-8 unchanged.

Rotation: VLN-CE stores ``start_rotation`` as a quaternion [x, y, z, w] about +y, Habitat's
agent facing -z at identity. finevln's yaw faces (cos yaw, 0, -sin yaw), so a Habitat
heading theta (rotation about +y) is yaw = theta + pi / 2.

Each episode in a file holds only habitat-lab's ``VLNEpisode`` fields (``VLNEPISODE_FIELDS``),
so ``habitat.datasets.vln.r2r_vln_dataset.VLNDatasetV1.from_json`` loads the files. The
embedded benchmark's simulator extras (``split``, ``start_yaw`` (exact radians),
``landmark_ids``, ``landmark_names``, ``landmark_phrases``, ``entities``, ``episode_index`` (the
trajectory's index in its scene folder), ``num_frames``, ``camera``, ``rgb_format``) live in the
episode's ``info`` dict, which VLNEpisode keeps. ``read_split`` lifts them back up, and still
reads files written before this layout (extras at the episode's top level).
"""

from __future__ import annotations

import json

import math
import re
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from finevln.core.episodes import Episode
from finevln.core.io import atomic_write_json, read_json


def yaw_to_quaternion(yaw: float) -> list[float]:
    """[x, y, z, w] of the rotation about +y that turns Habitat's -z forward into ``yaw``."""
    theta = yaw - math.pi / 2
    return [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]


def quaternion_to_yaw(q: Iterable[float]) -> float:
    x, y, z, w = (float(v) for v in q)
    # heading of the rotated -z axis projected on the floor (robust to tiny x / z parts)
    fx = -2.0 * (x * z + w * y)
    fz = -(1.0 - 2.0 * (x * x + y * y))
    return math.atan2(-fz, fx)


def tokenize(text: str) -> list[str]:
    """Lower-case word tokens (VLN-CE's instruction_tokens index a word list)."""
    return re.findall(r"[a-z0-9]+(?:-[a-z0-9]+)?", text.lower())


def build_vocab(texts: Iterable[str]) -> list[str]:
    """VLN-CE-style word list: padding and unknown first, then the sorted words."""
    words = sorted({w for t in texts for w in tokenize(t)})
    return ["<PAD>", "<UNK>"] + words


def episode_record(ep: Episode, vocab_index: dict[str, int], extras: dict[str, Any] | None = None) -> dict[str, Any]:
    """One VLN-CE episode dict (plus finevln's extras)."""
    unk = vocab_index.get("<UNK>", 1)
    rec = {
        "episode_id": ep.episode_id,
        "trajectory_id": ep.trajectory_id,
        "scene_id": ep.scene_id,
        "start_position": [float(v) for v in ep.start_position],
        "start_rotation": yaw_to_quaternion(ep.start_yaw),
        "goals": [{"position": [float(v) for v in ep.goal_position], "radius": float(ep.goal_radius)}],
        "instruction": {
            "instruction_text": ep.instruction,
            "instruction_tokens": [vocab_index.get(w, unk) for w in tokenize(ep.instruction)],
            **({"language": ep.language} if ep.language else {}),
        },
        "reference_path": [[float(v) for v in p] for p in ep.reference_path],
        "info": {"geodesic_distance": float(ep.geodesic_distance)},
        "split": ep.split,
        "start_yaw": float(ep.start_yaw),  # exact; the quaternion round trip is not bit-exact
        "landmark_ids": [int(i) for i in ep.landmark_ids],
        "landmark_names": list(ep.landmark_names),
    }
    rec.update(extras or {})
    return rec


# habitat-lab 0.3.3's VLNEpisode (habitat/tasks/vln/vln.py and its NavigationEpisode base):
# the only keys its from_json accepts in an episode.
VLNEPISODE_FIELDS = ("episode_id", "scene_id", "scene_dataset_config", "additional_obj_config_paths",
                     "start_position", "start_rotation", "info", "goals", "start_room", "shortest_paths",
                     "reference_path", "instruction", "trajectory_id")


def to_vlnepisode(rec: dict[str, Any]) -> dict[str, Any]:
    """The episode as VLNEpisode accepts it: every other key moved into ``info``."""
    out = {k: v for k, v in rec.items() if k in VLNEPISODE_FIELDS}
    extras = {k: v for k, v in rec.items() if k not in VLNEPISODE_FIELDS}
    out["info"] = {**(rec.get("info") or {}), **extras}
    return out


def from_vlnepisode(rec: dict[str, Any]) -> dict[str, Any]:
    """finevln's flat record: ``info``'s extras lifted to the top level (a key already at the
    top level, as in files written before ``to_vlnepisode``, wins)."""
    info = rec.get("info") if isinstance(rec.get("info"), dict) else {}
    return {**{k: v for k, v in info.items() if k not in VLNEPISODE_FIELDS}, **rec}


def write_split(root: Path, split: str, records: list[dict[str, Any]], gt: dict[str, dict[str, Any]], vocab: list[str]) -> tuple[Path, Path]:
    episodes_path = Path(root) / "episodes" / f"{split}.json.gz"
    gt_path = Path(root) / "episodes" / f"{split}_gt.json.gz"
    atomic_write_json(gt_path, gt, indent=None)
    atomic_write_json(episodes_path, {"episodes": [to_vlnepisode(r) for r in records],
                                      "instruction_vocab": {"word_list": vocab}}, indent=None)
    return episodes_path, gt_path


def _path3(points: Any, where: str) -> tuple[tuple[float, float, float], ...]:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{where}: expected a list of [x, y, z] points, got shape {arr.shape}")
    return tuple(tuple(map(float, p)) for p in arr)


def parse_episode(rec: dict[str, Any], split: str, gt: dict[str, Any] | None, where: str) -> Episode:
    """A typed Episode; ``reference_path`` is the gt ``locations`` when the gt file has them
    (the path VLN-CE's nDTW measures against), else the episode's own ``reference_path``."""
    eid = str(rec.get("episode_id", "?"))
    here = f"{where}: episode {eid}"
    try:
        goal = rec["goals"][0]
        instr = rec["instruction"]
        text = instr["instruction_text"] if isinstance(instr, dict) else str(instr)
        ref = rec.get("reference_path") or [rec["start_position"], goal["position"]]
        g = (gt or {}).get(eid)
        if g is not None and g.get("locations"):
            ref = g["locations"]
        info = rec.get("info") or {}
        geo = info.get("geodesic_distance", rec.get("geodesic_distance"))
        if geo is None:
            pts = np.asarray(ref, dtype=np.float64)
            geo = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        return Episode(
            episode_id=eid,
            trajectory_id=str(rec.get("trajectory_id", eid)),
            scene_id=str(rec["scene_id"]),
            split=str(rec.get("split", split)),
            instruction=str(text),
            start_position=tuple(map(float, rec["start_position"])),  # type: ignore[arg-type]
            start_yaw=float(rec["start_yaw"]) if "start_yaw" in rec else quaternion_to_yaw(rec["start_rotation"]),
            goal_position=tuple(map(float, goal["position"])),  # type: ignore[arg-type]
            goal_radius=float(goal.get("radius", 3.0)),
            reference_path=_path3(ref, here + ", reference_path"),
            geodesic_distance=float(geo),
            landmark_ids=tuple(int(i) for i in rec.get("landmark_ids", ())),
            landmark_names=tuple(str(n) for n in rec.get("landmark_names", ())),
            language=str(instr.get("language") or "") if isinstance(instr, dict) else "",
        )
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise ValueError(f"{here}: missing or bad field ({type(e).__name__}: {e})") from e


RXR_ROLES = ("guide", "follower")


def _split_files(root: Path, split: str) -> tuple[Path, Path] | None:
    """(episodes file, gt file) of ``split`` in any of the three layouts, or None."""
    candidates = [(root / "episodes" / f"{split}.json.gz", root / "episodes" / f"{split}_gt.json.gz"),
                  (root / split / f"{split}.json.gz", root / split / f"{split}_gt.json.gz")]
    for role in RXR_ROLES:
        if split.endswith("_" + role):
            base = split[: -len(role) - 1]
            candidates.append((root / base / f"{base}_{role}.json.gz", root / base / f"{base}_{role}_gt.json.gz"))
    for episodes, gt in candidates:
        if episodes.is_file():
            return episodes, gt
    return None


def known_splits(root: str | Path) -> list[str]:
    """Every split name ``locate_split`` accepts under ``root`` (RxR ones as ``{split}_{role}``)."""
    root = Path(root)
    found = {p.name[: -len(".json.gz")] for p in (root / "episodes").glob("*.json.gz") if not p.name.endswith("_gt.json.gz")}
    for p in root.glob("*/*.json.gz"):
        stem = p.name[: -len(".json.gz")]
        if stem.endswith("_gt") or not stem.startswith(p.parent.name):
            continue
        rest = stem[len(p.parent.name):]
        if rest == "" or rest.lstrip("_") in RXR_ROLES:
            found.add(stem)
    return sorted(found)


def locate_split(root: str | Path, split: str) -> tuple[Path, Path]:
    """The episode and gt files of ``split``; a clear error for an unknown split or RxR role."""
    root = Path(root)
    files = _split_files(root, split)
    if files is not None:
        return files
    known = known_splits(root)
    base, _, role = split.rpartition("_")
    roles_here = sorted(s[len(base) + 1:] for s in known if base and s.startswith(base + "_") and s[len(base) + 1:] in RXR_ROLES)
    if roles_here and role not in RXR_ROLES:
        raise FileNotFoundError(f"{root}: unknown RxR role {role!r} in split {split!r}; roles are {', '.join(RXR_ROLES)} "
                                f"(found for {base}: {', '.join(roles_here)})")
    if (root / split).is_dir() and any((root / split).glob(f"{split}_*.json.gz")):
        roles = sorted({p.name[len(split) + 1: -len('.json.gz')] for p in (root / split).glob(f"{split}_*.json.gz")} - {"gt"})
        raise FileNotFoundError(f"{root}: split {split!r} is an RxR-CE split with one file per role; name it "
                                f"{split}_<role> ({', '.join(f'{split}_{r}' for r in roles if not r.endswith('_gt'))})")
    raise FileNotFoundError(f"{root}: no split {split!r}: expected episodes/{split}.json.gz (finevln), {split}/{split}.json.gz "
                            f"(R2R-CE) or <split>/<split>_<role>.json.gz named <split>_<role> (RxR-CE); splits found: "
                            f"{', '.join(known) or 'none'}")


def read_split(root: Path, split: str) -> tuple[list[dict[str, Any]], dict[str, Any], Path]:
    """Raw episode records and the gt dict (empty when there is no gt file)."""
    path, gt_path = locate_split(root, split)
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise ValueError(f"{path}: expected {{'episodes': [...]}} (VLN-CE format)")
    gt = read_json(gt_path) if gt_path.exists() else {}
    if not isinstance(gt, dict):
        raise ValueError(f"{gt_path}: expected a mapping episode_id -> {{'locations': ...}}")
    episodes = [from_vlnepisode(r) if isinstance(r, dict) else r for r in data["episodes"]]
    return episodes, gt, path


_VERSION = re.compile(r"(R2R_VLNCE|RxR_VLNCE)_(v[0-9][0-9.-]*)")


def dataset_version(path: str | Path) -> tuple[str, str] | None:
    """(family, version) named by a VLN-CE data directory in ``path``, e.g.
    ``("R2R_VLNCE", "v1-3")`` for ``.../R2R_VLNCE_v1-3_preprocessed/val_unseen``; None if no part names one."""
    for part in reversed(Path(path).resolve().parts):
        m = _VERSION.match(part)
        if m:
            return m.group(1), m.group(2)
    return None


VLNCE_SUCCESS_DISTANCE = 3.0  # R2R-CE / RxR-CE


def default_success_distance(data_root: str | Path) -> float:
    """The threshold a data root was made for: ``dataset.json``'s ``success_distance`` (the
    generator writes it), else VLN-CE's 3.0 m."""
    meta = Path(data_root) / "dataset.json"
    if meta.exists():
        try:
            return float(json.loads(meta.read_text())["success_distance"])
        except (KeyError, ValueError, TypeError) as e:
            raise ValueError(f"{meta}: no valid 'success_distance' ({e})") from e
    return VLNCE_SUCCESS_DISTANCE
