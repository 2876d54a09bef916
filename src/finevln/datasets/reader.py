"""One reader for demonstrations on disk: ``open_dataset(root, split) -> Dataset``.

Two layouts are recognised:

- finevln / VLN-CE (what ``finevln generate`` and ``finevln collect`` write):
  ``<root>/episodes/{split}.json.gz`` (+ ``_gt``), trajectories in
  ``<root>/trajectories/<split>/<scene_id>/`` (LeRobot v2.1; an episode's ``trajectory_dir``
  names the folder where the scene id is a path, as Habitat's ``mp3d/<scan>/<scan>.glb``),
  scenes in ``<root>/scenes/<scene_id>.json``; VLN-CE's own R2R-CE ``{split}/{split}.json.gz``
  and RxR-CE ``{split}/{split}_{role}.json.gz`` (split ``{split}_{role}``) episode files, which
  have no trajectories (``vlnce.locate_split``).
- InternData-N1 (LeRobot v2.1, docs/formats.md): ``<root>/<split>/<scene>/meta/episodes.jsonl`` with
  data and per-frame images; every instruction of a trajectory (``tasks`` joined by
  ``<INSTRUCTION_SEP>``) becomes one episode ``<scene>/<index>/<k>`` sharing its frames. There
  are no entity boxes (empty arrays), no geodesic distances (the path length stands in) and
  poses are taken as Habitat camera-to-world (OpenGL axes, y up, -z forward; unconfirmed).

Frames are loaded lazily, when ``Demonstration.rgb`` / ``.depth`` is first read.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

import numpy as np

from finevln.datasets import lerobot as lr
from finevln.core.episodes import Demonstration, Episode
from finevln.datasets.vlnce import locate_split, parse_episode, read_split
from finevln.core.motion import moved_points  # VLN-CE's gt locations: positions that moved
from finevln.core.errors import FinevlnError

INSTRUCTION_SEP = "<INSTRUCTION_SEP>"
_POSE = re.compile(r"^pose\.(\d+)cm_(-?\d+)deg$")
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL camera axes -> OpenCV


class EpisodeNotFoundError(FinevlnError, KeyError):
    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclass
class _Trajectory:
    scene_dir: Path
    episode_index: int
    cam: str  # "150cm_0deg"
    pose_convention: str  # "opencv" | "opengl"
    rgb_ext: str = "jpg"


@dataclass
class Dataset:
    root: Path
    split: str
    layout: str  # "finevln" or "interndata"
    episodes: list[Episode]
    _trajectories: dict[str, _Trajectory] = field(repr=False, default_factory=dict)
    _routes: dict[str, Any] = field(repr=False, default_factory=dict)
    _by_id: dict[str, Episode] = field(repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        self._by_id = {e.episode_id: e for e in self.episodes}

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, episode_id: str) -> Episode:
        try:
            return self._by_id[str(episode_id)]
        except KeyError:
            sample = ", ".join(list(self._by_id)[:3])
            raise EpisodeNotFoundError(
                f"episode {episode_id!r} does not exist in {self.root} split {self.split!r} "
                f"({len(self._by_id)} episodes, e.g. {sample})"
            ) from None

    def scene(self, scene_id: str) -> Any:
        from finevln.datasets.scenes import load_scene

        return load_scene(self.root, scene_id)

    def route(self, episode_id: str) -> tuple[tuple[float, float, float], ...]:
        """The sparse route of the episode file (VLN-CE's ``reference_path``)."""
        self.episode(episode_id)
        return self._routes.get(str(episode_id), self.episode(episode_id).reference_path)

    def demonstration(self, episode_id: str) -> Demonstration:
        episode = self.episode(episode_id)
        traj = self._trajectories.get(episode.episode_id)
        if traj is None:
            raise FileNotFoundError(f"episode {episode_id!r}: no trajectory recorded for it in {self.root}")
        return _read_demonstration(episode, traj)


def open_dataset(root: str | Path, split: str) -> Dataset:
    root = Path(root)
    try:
        locate_split(root, split)
    except FileNotFoundError as e:
        if (root / split).is_dir() and any((root / split).glob("*/meta/episodes.jsonl")):
            return _open_interndata(root, split)
        interndata = sorted({p.parent.parent.parent.name for p in root.glob("*/*/meta/episodes.jsonl")})
        if interndata:
            raise FileNotFoundError(f"{e}; InternData-N1 splits ({split}/<scene>/meta/episodes.jsonl) found: "
                                    f"{', '.join(interndata)}") from None
        raise
    return _open_finevln(root, split)


def _open_finevln(root: Path, split: str) -> Dataset:
    records, gt, path = read_split(root, split)
    episodes, trajectories, routes = [], {}, {}
    for rec in records:
        ep = parse_episode(rec, split, gt, str(path))
        episodes.append(ep)
        routes[ep.episode_id] = tuple(tuple(map(float, p)) for p in rec.get("reference_path", ()))
        if "episode_index" in rec:
            scene_dir = root / "trajectories" / split / str(rec.get("trajectory_dir", ep.scene_id))
            trajectories[ep.episode_id] = _Trajectory(scene_dir, int(rec["episode_index"]), rec.get("camera", lr.camera_key()),
                                                      "opencv", rec.get("rgb_format", "jpg"))
    return Dataset(root, split, "finevln", episodes, trajectories, routes)


def _open_interndata(root: Path, split: str) -> Dataset:
    episodes, trajectories = [], {}
    for meta in sorted((root / split).glob("*/meta/episodes.jsonl")):
        scene_dir = meta.parent.parent
        scene = scene_dir.name
        for row in lr.read_jsonl(meta):
            where = f"{meta}: episode_index {row.get('episode_index')}"
            try:
                idx = int(row["episode_index"])
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{where}: bad or missing episode_index") from e
            tasks = row.get("tasks", [])
            texts = [t for item in ([tasks] if isinstance(tasks, str) else tasks) for t in str(item).split(INSTRUCTION_SEP)]
            texts = [t.strip() for t in texts if t.strip()] or [""]
            table = lr.read_parquet(lr.parquet_path(scene_dir, idx), f"{scene} episode {idx}")
            cam, poses = _pose_column(table, f"{scene} episode {idx}")
            cv = _to_opencv(poses, "opengl")
            height = int(cam.split("cm")[0]) / 100.0
            pos = cv[:, :3, 3] - np.array([0.0, height, 0.0])
            yaws = _yaws(cv)
            path = moved_points(pos)
            length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
            traj_id = f"{scene}/{idx:06d}"
            for k, text in enumerate(texts):
                ep = Episode(
                    episode_id=f"{traj_id}/{k}", trajectory_id=traj_id, scene_id=scene, split=split, instruction=text,
                    start_position=tuple(map(float, pos[0])), start_yaw=float(yaws[0]),  # type: ignore[arg-type]
                    goal_position=tuple(map(float, pos[-1])), goal_radius=3.0,  # type: ignore[arg-type]
                    reference_path=tuple(tuple(map(float, p)) for p in path), geodesic_distance=length,
                )
                episodes.append(ep)
                trajectories[ep.episode_id] = _Trajectory(scene_dir, idx, cam, "opengl", _rgb_ext(scene_dir, idx, cam))
    return Dataset(root, split, "interndata", episodes, trajectories)


def _pose_column(table: dict[str, np.ndarray], what: str) -> tuple[str, np.ndarray]:
    for name in table:
        m = _POSE.match(name)
        if m:
            poses = np.asarray(np.stack([np.asarray(p, dtype=np.float64).reshape(-1) for p in table[name]]))
            if poses.shape[1] != 16:
                raise ValueError(f"{what}: column {name} must hold 4x4 poses (16 floats), got {poses.shape[1]}")
            return f"{m.group(1)}cm_{m.group(2)}deg", poses.reshape(-1, 4, 4)
    raise ValueError(f"{what}: no pose.<H>cm_<P>deg column (columns: {', '.join(table)})")


def _to_opencv(poses: np.ndarray, convention: str) -> np.ndarray:
    return poses @ _GL_TO_CV if convention == "opengl" else poses


def _yaws(cv_poses: np.ndarray) -> np.ndarray:
    fwd = cv_poses[:, :3, 2]
    return np.arctan2(-fwd[:, 2], fwd[:, 0])


def _rgb_ext(scene_dir: Path, idx: int, cam: str) -> str:
    for ext in ("jpg", "png"):
        if lr.frame_path(scene_dir, idx, 0, "rgb", cam, ext).exists():
            return ext
    return "jpg"


def _read_demonstration(episode: Episode, traj: _Trajectory) -> Demonstration:
    what = f"episode {episode.episode_id}"
    table = lr.read_parquet(lr.parquet_path(traj.scene_dir, traj.episode_index), what)
    if "action" not in table:
        raise ValueError(f"{what}: {lr.parquet_path(traj.scene_dir, traj.episode_index)} has no 'action' column")
    actions = np.asarray(table["action"], dtype=np.int64)
    n = len(actions)
    cam, poses = _pose_column(table, what)
    poses = _to_opencv(poses, traj.pose_convention)
    if "position" in table:
        positions = np.stack(table["position"]).astype(np.float64)
        yaws = np.asarray(table["yaw"], dtype=np.float64)
    else:
        positions = poses[:, :3, 3] - np.array([0.0, int(cam.split("cm")[0]) / 100.0, 0.0])
        yaws = _yaws(poses)
    if "intrinsics" in table:
        intrinsics = np.asarray(table["intrinsics"][0], dtype=np.float64).reshape(3, 3)
    else:  # InternData: from the image size, Habitat's default 90-degree HFOV (assumed)
        h, w = lr.load_image(lr.frame_path(traj.scene_dir, traj.episode_index, 0, "rgb", cam, traj.rgb_ext), what).shape[:2]
        f = (w / 2.0) / math.tan(math.radians(90.0) / 2)
        intrinsics = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
    if "boxes" in table:
        ids = np.asarray(table["entity_ids"][0], dtype=np.int64)
        e = len(ids)
        boxes = np.stack(table["boxes"]).astype(np.float32).reshape(n, e, 4)
        visible = np.stack(table["visible"]).astype(bool).reshape(n, e)
    else:
        ids, boxes, visible = np.zeros(0, np.int64), np.zeros((n, 0, 4), np.float32), np.zeros((n, 0), bool)
    names = _entity_names(traj, ids)
    waypoints = np.stack(table["waypoint"]).astype(np.float64) if "waypoint" in table else None
    rollout = rollout_columns(table, n)
    rgb_paths = [lr.frame_path(traj.scene_dir, traj.episode_index, t, "rgb", cam, traj.rgb_ext) for t in range(n)]
    depth_paths = [lr.frame_path(traj.scene_dir, traj.episode_index, t, "depth", cam, "png") for t in range(n)]
    load_depth = partial(lr.load_depth_frames, depth_paths, what) if depth_paths and depth_paths[0].exists() else None
    return Demonstration(
        episode=episode, actions=actions, positions=positions, yaws=yaws, poses=poses, intrinsics=intrinsics,
        entity_ids=ids, entity_names=names, boxes=boxes, visible=visible, waypoints=waypoints, **rollout,
        _load_rgb=partial(lr.load_rgb_frames, rgb_paths, what), _load_depth=load_depth,
    )


# A DAgger rollout's columns (docs/dagger.md) -> the ``Demonstration`` fields they fill.
ROLLOUT_COLUMNS = {"executed_action": ("executed_actions", np.int64), "expert_plan": ("label_chunks", np.int64),
                   "expert_trajectory": ("label_trajectory", np.float32),
                   "expert_trajectory_mask": ("label_trajectory_mask", bool)}


def rollout_columns(table: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The ``Demonstration`` fields of a DAgger rollout's columns present in ``table``."""
    out = {}
    for column, (name, dtype) in ROLLOUT_COLUMNS.items():
        if column in table:
            values = np.asarray(table[column])
            out[name] = np.asarray(np.stack(values) if values.dtype == object else values, dtype=dtype)
    if "label_trajectory" in out:
        out["label_trajectory"] = out["label_trajectory"].reshape(n, -1, 3)
    return out


def _entity_names(traj: _Trajectory, ids: np.ndarray) -> tuple[str, ...]:
    if len(ids) == 0:
        return ()
    names = _meta_entity_names(str(traj.scene_dir))  # a simulator's own scenes (Habitat) list them in meta
    if not names:
        root = traj.scene_dir.parent.parent.parent  # <root>/trajectories/<split>/<scene>
        names = _scene_names(str(root), traj.scene_dir.name)
    missing = [int(i) for i in ids if int(i) not in names]
    if missing:
        raise ValueError(f"{traj.scene_dir}: entity ids {missing} are not in scene {traj.scene_dir.name}")
    return tuple(names[int(i)] for i in ids)


@lru_cache(maxsize=64)
def _meta_entity_names(scene_dir: str) -> dict[int, str]:
    """``meta/info.json``'s ``entities`` ({id: name}, what ``finevln collect`` writes), or {}."""
    import json

    info = Path(scene_dir) / "meta" / "info.json"
    if not info.is_file():
        return {}
    try:
        entities = json.loads(info.read_text()).get("entities") or {}
        return {int(k): str(v) for k, v in entities.items()}
    except (ValueError, AttributeError) as e:
        raise ValueError(f"{info}: bad 'entities' mapping ({e})") from e


@lru_cache(maxsize=64)
def _scene_names(root: str, scene_id: str) -> dict[int, str]:
    from finevln.datasets.scenes import load_scene

    return {e.entity_id: e.name for e in load_scene(root, scene_id).entities}
