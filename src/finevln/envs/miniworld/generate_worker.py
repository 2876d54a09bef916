"""The generator's worker: one MiniWorld env per process, one episode per ``run_unit``.

For an episode: draw routes until one passes (the expert reaches every approach point, sees
every instruction landmark at least once and stops within a third of the success distance),
write its RGB / depth frames and its parquet, then its record (the finished marker).
Rejected draws are counted by reason.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from finevln.datasets import lerobot as lr
from finevln.core.episodes import Episode
from finevln.datasets.vlnce import episode_record
from finevln.core.actions import Action
from finevln.core.motion import moved_points
from finevln.core.io import atomic_write_json


def record_path(root: Path, unit: Any) -> Path:
    return Path(root) / "_generate" / unit.split / unit.scene_id / f"{unit.index:06d}.json"


_STATE: dict[str, Any] = {}


def init_worker(root: str, cfg: Any) -> None:
    from finevln.envs.miniworld.env import EnvConfig, MiniWorldNavEnv

    _STATE.clear()
    _STATE.update(root=Path(root), cfg=cfg, planners={})
    _STATE["env"] = MiniWorldNavEnv(EnvConfig(width=cfg.width, height=cfg.height, max_steps=cfg.max_steps), data_root=root)


PLANNER_MARGIN = 0.1  # metres of clearance the route planner and the expert keep from walls and entities


def make_planner(spec: Any, cfg: Any) -> Any:
    """The route planner of a house (``cfg``: the ``GenerateConfig``), on the expert's grid."""
    from finevln.envs.miniworld.grid import OccupancyGrid
    from finevln.envs.miniworld.routes import RoutePlanner

    return RoutePlanner(spec, OccupancyGrid.build(spec, margin=PLANNER_MARGIN), cfg.route)


def _planner(scene_id: str) -> Any:
    planners = _STATE["planners"]
    if scene_id not in planners:
        spec = _STATE["env"].scene(scene_id)
        planners.clear()  # one house at a time is enough: units arrive grouped by scene
        planners[scene_id] = make_planner(spec, _STATE["cfg"])
    return planners[scene_id]


def route_draws(unit: Any, planner: Any, cfg: Any, rng: np.random.Generator) -> Iterator[tuple[Any, str]]:
    """The route draws of ``unit``, in the generator's order: (route, "") or (None, why the
    draw was rejected); ``rng`` is the unit's, shared with what comes after (the instruction).
    The number of landmarks is drawn once, so that hard (long) routes are not crowded out by
    easy ones; after every quarter of the tries without success it drops by one. A shared-start
    group without a start pose yields (None, "no_shared_start") once."""
    k = int(rng.integers(cfg.route.min_landmarks, cfg.route.max_landmarks + 1))
    step_down = max(1, cfg.max_route_tries // 4)
    start_pose, goal_ids = None, None
    if unit.start_seed:  # a shared-start group: the same pose for every member, disjoint goals
        shared = planner.shared_start(np.random.default_rng(unit.start_seed), unit.group_size)
        if shared is None:
            yield None, "no_shared_start"
            return
        start_pose, goals = (shared[0], shared[1]), shared[2]
        goal_ids = goals[unit.member::unit.group_size]
    for attempt in range(cfg.max_route_tries):
        if attempt and attempt % step_down == 0:
            k = max(cfg.route.min_landmarks, k - 1)
        yield planner.sample_with_reason(rng, k, start_pose=start_pose, goal_ids=goal_ids)


def sparse_path(route: Any) -> tuple[tuple[float, float, float], ...]:
    """The episode file's ``reference_path`` of a route: its start and every leg's points, rounded."""
    start = (round(route.start[0], 4), 0.0, round(route.start[1], 4))
    return (start,) + tuple((round(float(p[0]), 4), 0.0, round(float(p[1]), 4)) for leg in route.legs for p in leg[1:])


def recorded_route(unit: Any, planner: Any, cfg: Any, reference_path: Any, landmark_ids: Any) -> Any:
    """The exact route the expert of an episode followed, from what its episode file keeps
    (the rounded ``reference_path`` of ``sparse_path``, ``finevln.datasets.reader.Dataset.route``,
    and its landmark ids): the unit's draws replayed until one gives both (an identical draw
    would have been judged identically, so the first match is the accepted one); None when none
    does (data of another generator version)."""
    want = tuple(tuple(float(v) for v in p) for p in reference_path)
    rng = np.random.default_rng(unit.seed)
    for route, _ in route_draws(unit, planner, cfg, rng):
        if route is not None and tuple(route.landmark_ids) == tuple(landmark_ids) and sparse_path(route) == want:
            return route
    return None


def run_unit(unit: Any) -> dict[str, Any]:
    try:
        return _run(unit)
    except Exception as e:  # reported by the parent with the episode named
        import traceback

        return {"episode_id": unit.episode_id, "error": f"{unit.episode_id}: {type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}"}


def _give_up(root: Path, unit: Any, reason: str, rejections: dict[str, int]) -> dict[str, Any]:
    """Record a unit as failed (counted by the merge, never retried)."""
    atomic_write_json(record_path(root, unit), {"failed": True, "reason": reason, "rejections": rejections})
    return {"episode_id": unit.episode_id, "failed": True}


def _run(unit: Any) -> dict[str, Any]:
    from finevln.envs.miniworld.expert import Expert
    from finevln.envs.miniworld.instructions import make_instruction

    root, cfg, env = _STATE["root"], _STATE["cfg"], _STATE["env"]
    planner = _planner(unit.scene_id)
    spec = planner.spec
    rng = np.random.default_rng(unit.seed)
    rejections: Counter = Counter()
    for route, why in route_draws(unit, planner, cfg, rng):
        if why == "no_shared_start":
            return _give_up(root, unit, f"no start pose with {unit.group_size} goals in range",
                            {"route_no_shared_start": 1})
        if route is None:
            rejections["route_" + why] += 1
            continue
        episode = _episode(unit, route, cfg)
        env.reset(episode, scene=spec)
        episode = dataclasses.replace(episode, geodesic_distance=round(env.geodesic_distance(), 4))
        trace = Expert(env, planner.grid, cfg.max_steps).run(route)
        if not trace.reached:
            rejections["expert_" + trace.failure.split(" ")[0]] += 1
            continue
        vis = np.asarray([o.visible for o in trace.observations])
        col = {int(e): i for i, e in enumerate(trace.observations[0].entity_ids)}
        if not all(vis[:, col[i]].any() for i in route.landmark_ids):
            rejections["landmark_never_visible"] += 1
            continue
        final = env.geodesic_distance()
        if final >= cfg.success_distance / 3:
            rejections["stopped_far_from_goal"] += 1
            continue
        break
    else:
        return _give_up(root, unit, f"no valid route in {cfg.max_route_tries} draws", dict(rejections))

    instruction = make_instruction(spec, route, rng, cfg.instructions)
    episode = dataclasses.replace(episode, instruction=instruction.text)
    obs = trace.observations
    n = len(obs)
    scene_dir = root / "trajectories" / unit.split / unit.scene_id
    lr.write_frames(scene_dir, unit.index, [o.rgb for o in obs], [o.depth for o in obs], lr.camera_key(),
                    cfg.rgb_format, cfg.jpeg_quality)
    positions = np.asarray([o.position for o in obs])
    distances = np.asarray([env.geodesic_distance(p) for p in positions])
    lr.write_parquet(scene_dir, unit.index, {
        "action": trace.actions,
        "pose": np.asarray([o.pose for o in obs]),
        "position": positions,
        "yaw": [o.yaw for o in obs],
        "waypoint": trace.waypoints,
        "distance_to_goal": distances,
        "intrinsics": np.asarray([o.intrinsics for o in obs]),
        "entity_ids": obs[0].entity_ids,
        "boxes": np.asarray([o.boxes for o in obs]),
        "visible": vis,
    })
    moved = moved_points(positions)  # VLN-CE's gt locations (what nDTW compares against)
    extras = {
        "landmark_phrases": list(instruction.landmark_phrases),
        "entities": [dict(entity_id=e.entity_id, name=e.name, category=e.category, color=e.color,
                          position=list(e.position), size=list(e.size)) for e in spec.entities],
        "episode_index": unit.index,
        "num_frames": n,
        "camera": lr.camera_key(),
        "rgb_format": cfg.rgb_format,
    }
    if unit.start_seed:
        extras["start_group"] = unit.index // unit.group_size  # the episodes of a house sharing this start pose
    record = {
        "episode": episode_record(episode, {}, extras),
        "gt": {"locations": [[round(float(v), 6) for v in p] for p in moved], "actions": [int(a) for a in trace.actions],
               "forward_steps": int(sum(a == Action.MOVE_FORWARD for a in trace.actions))},
        "meta": {"episode_index": unit.index, "length": n, "tasks": [instruction.text]},
        "stats": {
            "landmarks_not_visible_at_start": int(sum(not vis[0, col[i]] for i in route.landmark_ids)),
            "path_length": float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum()),
            "route_length": route.length,
        },
        "rejections": dict(rejections),
    }
    atomic_write_json(record_path(root, unit), record)
    return {"episode_id": unit.episode_id, "steps": n}


def _episode(unit: Any, route: Any, cfg: Any) -> Episode:
    """The episode of a route; the geodesic distance is filled in once the env has the goal,
    the instruction once the route is accepted."""
    from finevln.envs.miniworld.routes import Route

    assert isinstance(route, Route)
    sparse = sparse_path(route)
    start = sparse[0]
    goal = (round(route.goal[0], 4), 0.0, round(route.goal[1], 4))
    spec = _STATE["env"].scene(unit.scene_id)
    return Episode(
        episode_id=unit.episode_id,
        trajectory_id=unit.episode_id,
        scene_id=unit.scene_id,
        split=unit.split,
        instruction="",
        start_position=start,
        start_yaw=round(route.start_yaw, 6),
        goal_position=goal,
        goal_radius=cfg.success_distance,
        reference_path=tuple(sparse),
        geodesic_distance=0.0,
        landmark_ids=tuple(route.landmark_ids),
        landmark_names=tuple(spec.entity(i).name for i in route.landmark_ids),
    )
