"""Expert demonstrations from a simulator's shortest-path follower (VLN-CE's oracle), written
in the layout ``finevln generate`` writes and ``datasets.reader.open_dataset`` reads, so
``prepare`` and ``train`` run on them unchanged:

    OUT/episodes/{split}.json.gz (+ _gt)            once every episode of the split is done
    OUT/trajectories/{split}/<scan>/                LeRobot v2.1 (meta/, data/, videos/)
    OUT/_collect/{split}/<scan>/<index>.json        one record per finished episode

Sharded over ranks by scene (``RANK`` / ``WORLD_SIZE``, as evaluation is); an episode's index
in its scene folder is its position among the scene's episodes sorted by id, so it does not
depend on the number of ranks. Resumable: an episode whose record exists is skipped; its
frames and parquet are written before the record, each atomically. Works with any env that
has ``reset`` / ``step`` / ``geodesic_distance`` / ``entity_names`` and ``expert_action()``
(``HabitatNavEnv``; the tests use a stand-in).
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from finevln.core.actions import Action
from finevln.core.io import atomic_write_json, read_json
from finevln.core.motion import moved_points
from finevln.datasets import lerobot as lr
from finevln.datasets.reader import open_dataset
from finevln.datasets.vlnce import build_vocab, episode_record, tokenize, write_split
from finevln.envs.habitat.episodes import scene_name


@dataclass(frozen=True)
class CollectSettings:
    max_steps: int = 500
    success_distance: float = 3.0  # an expert episode that stops farther from the goal is counted as failed
    rgb_format: str = "jpg"  # InternData-N1 stores JPEG
    jpeg_quality: int = 95
    camera: str = lr.camera_key(125, 0)  # R2R-CE's camera height; HabitatTaskConfig.camera_key

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.rgb_format not in ("jpg", "png"):
            raise ValueError(f"rgb_format must be 'jpg' or 'png', got {self.rgb_format!r}")


def record_path(out: Path, split: str, scene: str, index: int) -> Path:
    return Path(out) / "_collect" / split / scene / f"{index:06d}.json"


def plan(episodes: list[Any]) -> list[tuple[Any, str, int]]:
    """(episode, scene folder, index in it) for every episode, scenes and ids sorted."""
    by_scene: dict[str, list[Any]] = {}
    for e in episodes:
        by_scene.setdefault(scene_name(e.scene_id), []).append(e)
    out = []
    for scene in sorted(by_scene):
        for i, e in enumerate(sorted(by_scene[scene], key=lambda e: e.episode_id)):
            out.append((e, scene, i))
    return out


def shard(units: list[tuple[Any, str, int]], rank: int, world_size: int) -> list[tuple[Any, str, int]]:
    scenes = sorted({s for _, s, _ in units})
    mine = {s for i, s in enumerate(scenes) if i % world_size == rank}
    return [u for u in units if u[1] in mine]


def collect_episode(env: Any, episode: Any, settings: CollectSettings) -> tuple[list[Any], list[int]]:
    """Observations and actions of the expert from the episode's start to STOP (frame t is the
    observation before action t; the last action is STOP, added at the step limit)."""
    obs = [env.reset(episode)]
    actions: list[int] = []
    while True:
        a = int(Action.STOP) if len(actions) >= settings.max_steps - 1 else int(env.expert_action())
        actions.append(a)
        if a == Action.STOP:
            return obs, actions
        obs.append(env.step(a))


def collect(episodes_root: str | Path, split: str, out: str | Path, make_env: Callable[[], Any],
            settings: CollectSettings = CollectSettings(), *, rank: int | None = None, world_size: int | None = None,
            limit: int | None = None, progress: bool = True, source: dict[str, Any] | None = None) -> dict[str, Any]:
    """Collect this rank's share of ``split``; merge the split's files once every episode is done."""
    rank = int(os.environ.get("RANK", 0)) if rank is None else rank
    world_size = int(os.environ.get("WORLD_SIZE", 1)) if world_size is None else world_size
    out = Path(out)
    episodes = sorted(open_dataset(episodes_root, split).episodes, key=lambda e: (e.scene_id, e.episode_id))
    if limit is not None:
        episodes = episodes[:limit]
    units = plan(episodes)
    mine = [u for u in shard(units, rank, world_size) if not record_path(out, split, u[1], u[2]).exists()]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(mine), desc=f"collect {split} rank {rank}", unit="ep", dynamic_ncols=True)
    env = make_env() if mine else None
    try:
        for episode, scene, index in mine:
            _write_episode(env, episode, scene, index, split, out, settings)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if env is not None:
            env.close()
    done = [u for u in units if record_path(out, split, u[1], u[2]).exists()]
    summary: dict[str, Any] = {"split": split, "episodes": len(units), "done": len(done), "collected_now": len(mine),
                               "merged": False}
    if len(done) == len(units):
        summary.update(merge(out, split, units, settings, source or {}))
        summary["merged"] = True
    return summary


def _write_episode(env: Any, episode: Any, scene: str, index: int, split: str, out: Path, settings: CollectSettings) -> None:
    obs, actions = collect_episode(env, episode, settings)
    final = float(env.geodesic_distance())
    if final >= settings.success_distance:
        atomic_write_json(record_path(out, split, scene, index), {
            "failed": True, "episode_id": episode.episode_id,
            "reason": f"expert stopped {final:.2f} m from the goal (>= {settings.success_distance} m)"})
        return
    scene_dir = out / "trajectories" / split / scene
    lr.write_frames(scene_dir, index, [o.rgb for o in obs], [o.depth for o in obs], settings.camera,
                    settings.rgb_format, settings.jpeg_quality)
    positions = np.asarray([o.position for o in obs], dtype=np.float64)
    lr.write_parquet(scene_dir, index, {
        "action": actions,
        "pose": np.asarray([o.pose for o in obs]),
        "position": positions,
        "yaw": [o.yaw for o in obs],
        "distance_to_goal": [env.geodesic_distance(p) for p in positions],
        "intrinsics": np.asarray([o.intrinsics for o in obs]),
        "entity_ids": obs[0].entity_ids,
        "boxes": np.asarray([o.boxes for o in obs]),
        "visible": np.asarray([o.visible for o in obs]),
    }, settings.camera)
    extras = {"episode_index": index, "num_frames": len(obs), "camera": settings.camera, "rgb_format": settings.rgb_format,
              "trajectory_dir": scene, "language": episode.language}
    record = {
        "episode": episode_record(episode, {}, extras),
        "gt": {"locations": [[round(float(v), 6) for v in p] for p in moved_points(positions)],
               "actions": [int(a) for a in actions],
               "forward_steps": int(sum(a == Action.MOVE_FORWARD for a in actions))},
        "meta": {"episode_index": index, "length": len(obs), "tasks": [episode.instruction]},
        "entities": {str(k): v for k, v in env.entity_names().items()},
        "final_distance": final,
    }
    atomic_write_json(record_path(out, split, scene, index), record)


def merge(out: Path, split: str, units: list[tuple[Any, str, int]], settings: CollectSettings,
          source: dict[str, Any]) -> dict[str, Any]:
    """The split's episode files and every scene folder's meta/ from the records (idempotent)."""
    records, failed = [], Counter()
    for _, scene, index in units:
        rec = read_json(record_path(out, split, scene, index))
        if rec.get("failed"):
            failed["stopped_far_from_goal"] += 1
        else:
            records.append((scene, rec))
    texts = [r["episode"]["instruction"]["instruction_text"] for _, r in records]
    vocab = build_vocab(texts)
    index_of = {w: i for i, w in enumerate(vocab)}
    eps = []
    for _, r in records:
        ep = dict(r["episode"])
        ep["instruction"] = dict(ep["instruction"], instruction_tokens=[index_of.get(w, 1) for w in tokenize(ep["instruction"]["instruction_text"])])
        eps.append(ep)
    write_split(out, split, eps, {r["episode"]["episode_id"]: r["gt"] for _, r in records}, vocab)
    by_scene: dict[str, list[tuple[dict, dict]]] = {}
    for scene, r in records:
        by_scene.setdefault(scene, []).append((r["meta"], r["entities"]))
    for scene, rows in by_scene.items():
        lr.write_scene_meta(out / "trajectories" / split / scene, [m for m, _ in rows], FEATURES, settings.camera,
                            extra={"entities": rows[0][1], "finevln": {"split": split, "scene": scene, **source}})
    summary = {"collected": len(records), "failed": dict(failed), "scenes": len(by_scene),
               "frames": int(sum(r["meta"]["length"] for _, r in records))}
    atomic_write_json(out / f"collect_{split}.json", {**summary, "source": source})
    return summary


FEATURES = {
    "action": {"dtype": "int64", "shape": [1], "names": ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]},
    "pose": {"dtype": "float64", "shape": [4, 4], "info": "camera-to-world, OpenCV axes (x right, y down, z forward)"},
    "position": {"dtype": "float64", "shape": [3], "info": "agent base [x, y, z] on the navmesh, y up"},
    "yaw": {"dtype": "float64", "shape": [1], "info": "radians, facing (cos yaw, 0, -sin yaw)"},
    "distance_to_goal": {"dtype": "float64", "shape": [1], "info": "geodesic (navmesh), metres"},
    "intrinsics": {"dtype": "float64", "shape": [3, 3], "info": "from the sensor's HFOV"},
    "entity_ids": {"dtype": "int64", "shape": ["E"], "info": "Matterport3D categories of the scene (meta/info.json entities)"},
    "boxes": {"dtype": "float32", "shape": ["E", 4], "info": "pixel xyxy of the largest instance, semantic sensor"},
    "visible": {"dtype": "bool", "shape": ["E"]},
}
