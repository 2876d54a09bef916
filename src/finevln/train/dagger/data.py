"""A round's rollouts on disk: a data root in the layout ``finevln generate`` writes, so the
reader, ``finevln show`` and the prepare pipeline take it as they take demonstrations.

    <round>/rollouts/round.json                         what the rollouts are a function of (checked on resume)
    <round>/rollouts/_rollout/<scene>/<index>.json      one finished episode (written last, atomically)
    <round>/rollouts/trajectories/train/<scene>/...     LeRobot v2.1: frames, parquet, meta/ (docs/dagger.md)
    <round>/rollouts/episodes/train.json.gz (+ _gt)     the rolled-out episodes, as in the data root
    <round>/rollouts/scenes/<scene>.json                their houses (copied: the root stands alone)
    <round>/rollouts/summary.json                       the round's counts, written once every episode is done

An episode's frames, then its parquet, then its record are written atomically, so a rerun skips
the finished episodes and redoes an interrupted one to the same bytes.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any, Callable

import numpy as np

from finevln.core.config import ConfigError
from finevln.core.io import atomic_write_bytes, atomic_write_json, read_json
from finevln.datasets import lerobot as lr
from finevln.train.dagger.rollout import RolloutSettings, episode_cap, episode_seed, frame_columns, roll_out, rollout_stats

RECORDS = "_rollout"
IDENTITY = "round.json"
SUMMARY = "summary.json"

# The rollout's own parquet columns (beside the demonstration's; ``action`` is the expert's label)
ROLLOUT_FEATURES = {
    "action": {"dtype": "int64", "shape": [1], "names": ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"],
               "info": "the expert's label at the visited frame (what it is trained on)"},
    "executed_action": {"dtype": "int64", "shape": [1], "info": "the discrete action executed from the frame; -1 = a "
                        "continuous move (executed_motion); the last frame of a capped episode: chosen, not executed"},
    "executed_motion": {"dtype": "float64", "shape": [2], "info": "(forward_m, turn_rad) of a continuous move, else 0"},
    "by_expert": {"dtype": "bool", "shape": [1], "info": "the coin (probability beta ** round) gave the step to the expert"},
    "learner_action": {"dtype": "int64", "shape": [1], "info": "the learner's action (continuous head: 0 = stop, "
                       "-1 = a move); -100 = the expert acted"},
    "learner_stop_ignored": {"dtype": "bool", "shape": [1], "info": "a learner STOP away from the goal, not taken"},
    "expert_plan": {"dtype": "int64", "shape": ["L"], "info": "the expert's next L actions from the frame, -100 past "
                    "its STOP (written when L > 1)"},
    "expert_trajectory": {"dtype": "float32", "shape": ["C", 3], "info": "(dx, dy, dyaw) of the frames the expert's "
                          "path from here reaches, in the agent frame (continuous head)"},
    "expert_trajectory_mask": {"dtype": "bool", "shape": ["C"]},
}


def record_path(root: Path, record: dict[str, Any]) -> Path:
    return root / RECORDS / str(record.get("trajectory_dir", record["scene_id"])) / f"{int(record['episode_index']):06d}.json"


def begin_round(root: Path, identity: dict[str, Any]) -> None:
    """Write ``round.json``, or check that the rollouts already here were made by the same
    policy, probability, seeds and episodes (else resuming would mix two rounds)."""
    path = root / IDENTITY
    if path.is_file():
        old = read_json(path)
        diff = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
        if diff:
            raise ConfigError(f"{path}: these rollouts were made with another {', '.join(diff)} "
                              f"({str(old.get(diff[0]))[:48]!r}, now {str(identity.get(diff[0]))[:48]!r}); delete "
                              f"{root.parent} to roll this round out again")
        return
    atomic_write_json(path, identity)


def collect_round(root: Path, data_root: Path, split: str, episode_ids: list[str], settings: RolloutSettings,
                  identity: dict[str, Any], *, train_seed: int, round_index: int, max_steps_factor: float,
                  learner: Callable[[], Any] | None, progress: bool = True) -> dict[str, Any]:
    """Roll out ``episode_ids`` of ``split`` into the data root ``root`` (module docstring);
    ``learner()`` builds the policy's agent (called once, only when the learner acts). Returns
    the round's summary (also ``summary.json``)."""
    from tqdm import tqdm

    from finevln.datasets.reader import open_dataset
    from finevln.datasets.vlnce import read_split
    from finevln.envs import make_env
    from finevln.envs.miniworld.expert import Expert
    from finevln.envs.miniworld.generate import plan_units
    from finevln.envs.miniworld.generate_worker import make_planner, recorded_route

    if (root / SUMMARY).is_file() and read_json(root / IDENTITY) == identity:
        return read_json(root / SUMMARY)
    root.mkdir(parents=True, exist_ok=True)
    begin_round(root, identity)
    generation = simulator_config(data_root)
    dataset = open_dataset(data_root, split)
    records = {r["episode_id"]: r for r in read_split(data_root, split)[0]}
    units = {u.episode_id: u for u in plan_units(generation)}
    lookahead = max(settings.lookahead, settings.waypoints)
    env = make_env(data_root, width=generation.width, height=generation.height,
                   max_steps=generation.max_steps + lookahead + 1)
    agent, planners = None, {}
    try:
        for episode_id in tqdm(episode_ids, desc=f"dagger round {round_index} rollouts", unit="ep", disable=not progress):
            record = records[episode_id]
            if record_path(root, record).is_file():
                continue
            episode = dataset.episode(episode_id)
            if episode.scene_id not in planners:
                planners.clear()  # episodes come grouped by house
                planners[episode.scene_id] = make_planner(env.scene(episode.scene_id), generation)
            planner = planners[episode.scene_id]
            route = recorded_route(units[episode_id], planner, generation, dataset.route(episode_id), episode.landmark_ids)
            if route is None:
                atomic_write_json(record_path(root, record), {"episode_id": episode_id, "failed": "route_not_recovered"})
                continue
            if agent is None and settings.expert_probability < 1.0:
                agent = learner()
            cap = episode_cap(dataset.demonstration(episode_id).num_frames, max_steps_factor, generation.max_steps)
            frames, done = roll_out(env, Expert(env, planner.grid), route, episode, agent, settings,
                                    episode_seed(train_seed, round_index, episode_id), cap)
            if not frames:
                atomic_write_json(record_path(root, record), {"episode_id": episode_id, "failed": done})
                continue
            write_episode(root, split, record, frames, generation)
            atomic_write_json(record_path(root, record), {
                "episode_id": episode_id, "cap": cap, **rollout_stats(frames, done),
                "meta": {"episode_index": int(record["episode_index"]), "length": len(frames),
                         "tasks": [episode.instruction]}})
    finally:
        env.close()
    return finish_round(root, data_root, split, episode_ids, records, env_entities(data_root, records, episode_ids))


def write_episode(root: Path, split: str, record: dict[str, Any], frames: list[Any], generation: Any) -> None:
    scene_dir = root / "trajectories" / split / str(record.get("trajectory_dir", record["scene_id"]))
    index = int(record["episode_index"])
    lr.write_frames(scene_dir, index, [f.obs.rgb for f in frames], [f.obs.depth for f in frames],
                    record.get("camera", lr.camera_key()), record.get("rgb_format", generation.rgb_format),
                    generation.jpeg_quality)
    columns, extra = frame_columns(frames)
    lr.write_parquet(scene_dir, index, columns, record.get("camera", lr.camera_key()), extra=extra)


def env_entities(data_root: Path, records: dict[str, Any], episode_ids: list[str]) -> dict[str, dict[str, str]]:
    """{scene: {entity id: name}} of the rolled-out houses (what the reader names boxes by)."""
    from finevln.datasets.scenes import load_scene

    scenes = sorted({records[e]["scene_id"] for e in episode_ids})
    return {s: {str(e.entity_id): e.name for e in load_scene(data_root, s).entities} for s in scenes}


def finish_round(root: Path, data_root: Path, split: str, episode_ids: list[str], records: dict[str, Any],
                 entities: dict[str, dict[str, str]]) -> dict[str, Any]:
    """The episode files, houses and scene metas of the rolled-out episodes (the source's records
    and gt, ``num_frames`` the rollout's), then ``summary.json``."""
    from finevln.datasets.vlnce import locate_split, write_split
    from finevln.envs.miniworld.generate import FEATURES

    done = {e: read_json(record_path(root, records[e])) for e in episode_ids}
    kept = [e for e in episode_ids if "failed" not in done[e]]
    path, gt_path = locate_split(data_root, split)
    gt = read_json(gt_path) if gt_path.exists() else {}
    vocab = read_json(path).get("instruction_vocab", {}).get("word_list", [])
    write_split(root, split, [dict(records[e], num_frames=done[e]["frames"]) for e in kept],
                {e: gt[e] for e in kept if e in gt}, vocab)
    by_scene: dict[str, list[dict[str, Any]]] = {}
    for e in kept:
        by_scene.setdefault(str(records[e].get("trajectory_dir", records[e]["scene_id"])), []).append(done[e]["meta"])
    for scene in sorted({records[e]["scene_id"] for e in kept}):  # the houses, so the root stands alone
        atomic_write_bytes(root / "scenes" / f"{scene}.json", (Path(data_root) / "scenes" / f"{scene}.json").read_bytes())
    for scene, metas in by_scene.items():
        lr.write_scene_meta(root / "trajectories" / split / scene, metas, {**FEATURES, **ROLLOUT_FEATURES},
                            extra={"entities": entities.get(scene, {}), "finevln": {"split": split, "scene_id": scene,
                                                                                    "dagger": read_json(root / IDENTITY)}})
    frames = [done[e]["frames"] for e in kept]
    summary = {
        "episodes": len(kept), "failed": dict(Counter(done[e]["failed"] for e in episode_ids if e not in kept)),
        "frames": int(sum(frames)), "mean_frames": float(np.mean(frames)) if frames else 0.0,
        "by_expert": int(sum(done[e]["by_expert"] for e in kept)),
        "learner_stops_ignored": int(sum(done[e]["learner_stops_ignored"] for e in kept)),
        "disagreements": int(sum(done[e]["disagreements"] for e in kept)),
        "done": dict(Counter(done[e]["done"] for e in kept)),
        "mean_final_distance": float(np.mean([done[e]["final_distance"] for e in kept])) if kept else math.nan,
    }
    atomic_write_json(root / SUMMARY, summary)
    return summary


def simulator_config(data_root: str | Path) -> Any:
    """The generation config of an embedded data root (its houses, routes and expert); a root
    without one (InternData-N1 / LeRobot trajectories without MiniWorld scenes, Habitat episodes)
    is refused: DAgger needs the simulator to roll out in and the expert to label every state."""
    from finevln.core.config import from_dict
    from finevln.envs.miniworld.generate import GenerateConfig

    root = Path(data_root)
    path = root / "generate_config.json"
    if not path.is_file() or not (root / "scenes").is_dir():
        raise ConfigError(f"{root}: dagger.rounds > 0 needs the embedded simulator (its houses in scenes/ and "
                          "generate_config.json, as `finevln generate` writes them) to roll the policy out and label "
                          "every visited state with the expert; this data root has none (InternData-N1 / LeRobot "
                          "demonstrations or Habitat episodes): set dagger.rounds=0")
    try:
        raw = json.loads(path.read_text())
        return from_dict(GenerateConfig, raw.get("config", raw), "generate")
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{path}: not a generation config ({e})") from None
