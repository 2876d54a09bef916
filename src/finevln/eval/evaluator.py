"""Parallel, resumable evaluation of an agent in a NavEnv over a split.

Each worker process owns one environment (MiniWorld shares GL state inside a process) and
one agent, built once by ``AgentSpec.build()``. Episodes are sharded across torchrun ranks
(by scene, as InternNav does), then spread over the worker processes of each rank.

Resumption: every finished episode is appended as one JSON line (flushed and fsynced) to
``<out>/episodes.rank<r>.jsonl``; a rerun skips the episode ids already there (a torn last
line from a crash is ignored and the episode redone). A worker that crashes (segfault, OOM)
breaks its process pool: the pool is rebuilt and the unfinished episodes are retried up to
``retries`` times; whatever still fails is written to ``failed.rank<r>.jsonl`` and counted in
the aggregate, never silently dropped. The episode count in every table is the number of
episodes actually evaluated.
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Protocol

import numpy as np

from finevln.core.actions import Action, Observation
from finevln.core.io import atomic_write_json


class Agent(Protocol):
    """What the evaluator drives. ``act`` returns a discrete ``Action`` id, or
    ``(forward_m, turn_rad, stop)`` for a continuous-trajectory policy."""

    def reset(self, episode: Any) -> None: ...

    def act(self, obs: Observation) -> int | tuple[float, float, bool]: ...


@dataclass(frozen=True)
class AgentSpec:
    """A picklable recipe for an agent, so each worker process builds its own.

    kind: "checkpoint" (a trained policy, ``path`` = checkpoint directory) or "expert"
    (replays the recorded reference actions; used to validate the benchmark and metrics).
    """

    kind: str
    path: str = ""
    device: str = "cpu"
    # FINE's location token l_t fed with the simulator's detections of the parsed landmarks at
    # test time (the paper discards the detector; a diagnostic of the train/test gap of l_t).
    detector_at_inference: bool = False

    def build(self, data_root: str, split: str) -> Agent:
        if self.kind == "checkpoint":
            from finevln.eval.agent import PolicyAgent

            return PolicyAgent.from_checkpoint(self.path, device=self.device,
                                               detector_at_inference=self.detector_at_inference)
        if self.kind == "expert":
            return ExpertAgent(data_root, split)
        raise ValueError(f"unknown agent kind {self.kind!r}; known kinds: checkpoint, expert")


class ExpertAgent:
    """Replays the demonstration's actions (the benchmark's shortest-path expert)."""

    def __init__(self, data_root: str, split: str):
        from finevln.datasets.reader import open_dataset

        self._dataset = open_dataset(data_root, split)
        self._actions: list[int] = []

    def reset(self, episode: Any) -> None:
        self._actions = [int(a) for a in self._dataset.demonstration(episode.episode_id).actions]

    def act(self, obs: Observation) -> int:
        return self._actions.pop(0) if self._actions else int(Action.STOP)


EMBEDDED_MAX_STEPS = 150  # the embedded default's expert needs 41 steps on average, at most ~90
VLNCE_MAX_STEPS = 500


def default_max_steps(data_root: str | os.PathLike, split: str | None = None) -> int:
    """VLN-CE's 500-step limit, or for the embedded benchmark (a ``dataset.json`` from
    ``finevln generate``) 150 steps (3.7x the expert's mean episode on the embedded default,
    1.7x its longest), raised to 1.7x the split's longest expert episode where the data set
    records a longer one; it keeps a policy that never stops from costing 500 renders per
    episode."""
    meta = Path(data_root) / "dataset.json"
    if not meta.is_file():
        return VLNCE_MAX_STEPS
    longest = 0
    try:
        splits = json.loads(meta.read_text()).get("splits", {})
        longest = int(splits.get(split, {}).get("max_steps", 0)) if split else 0
    except (ValueError, AttributeError):
        pass
    return max(EMBEDDED_MAX_STEPS, math.ceil(1.7 * longest))


@dataclass(frozen=True)
class EvalSettings:
    max_steps: int | None = None  # None: default_max_steps(data_root)
    success_distance: float | None = None  # None: the benchmark's default threshold
    exact_dtw: bool = True  # InternNav uses exact DTW; VLN-CE defaults to fastdtw
    retries: int = 2

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if self.success_distance is not None and self.success_distance <= 0:
            raise ValueError(f"success_distance must be positive, got {self.success_distance}")


# --------------------------------------------------------------------------- rollout


def rollout(env: Any, agent: Agent, episode: Any, max_steps: int) -> dict[str, Any]:
    """One episode: returns the agent path, actions, whether it called STOP, and the
    geodesic distances the metrics need."""
    obs = env.reset(episode)
    agent.reset(episode)
    if hasattr(agent, "set_scene_entities") and hasattr(env, "entity_names"):
        agent.set_scene_entities(env.entity_names())  # only used by an agent that detects at test time
    positions = [obs.position.tolist()]
    distances = [float(env.geodesic_distance())]
    actions: list[Any] = []
    called_stop = False
    for _ in range(max_steps):
        command = agent.act(obs)
        if isinstance(command, (tuple, list)):
            forward_m, turn_rad, stop = command
            if stop:
                env.step(int(Action.STOP))
                called_stop = True
                actions.append("stop")
                break
            obs = env.move(float(forward_m), float(turn_rad))
            actions.append([round(float(forward_m), 4), round(float(turn_rad), 4)])
        else:
            action = int(command)
            if action == Action.STOP:
                env.step(action)
                called_stop = True
                actions.append(action)
                break
            obs = env.step(action)
            actions.append(action)
        positions.append(obs.position.tolist())
        distances.append(float(env.geodesic_distance()))
    return {
        "positions": positions,
        "distances": distances,
        "actions": actions,
        "called_stop": called_stop,
        "steps": len(actions),
    }


def score(result: dict[str, Any], episode: Any, settings: EvalSettings, default_threshold: float) -> dict[str, float]:
    from finevln.eval import metrics

    threshold = settings.success_distance or default_threshold
    return metrics.episode_metrics(
        agent_path=np.asarray(result["positions"], dtype=np.float64),
        distances_to_goal=np.asarray(result["distances"], dtype=np.float64),
        reference_path=np.asarray(episode.reference_path, dtype=np.float64),
        start_distance=float(episode.geodesic_distance),
        called_stop=bool(result["called_stop"]),
        success_distance=threshold,
        exact_dtw=settings.exact_dtw,
    )


# --------------------------------------------------------------------------- workers

_WORKER: dict[str, Any] = {}


def _worker_init(data_root: str, split: str, spec: AgentSpec, env_kwargs: dict[str, Any]) -> None:
    import torch

    torch.set_num_threads(1)
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env

    _WORKER["dataset"] = open_dataset(data_root, split)
    _WORKER["episodes"] = {e.episode_id: e for e in _WORKER["dataset"].episodes}
    _WORKER["env"] = make_env(data_root, **env_kwargs)
    _WORKER["agent"] = spec.build(data_root, split)


def _worker_run(episode_id: str, settings: EvalSettings, default_threshold: float) -> dict[str, Any]:
    episode = _WORKER["episodes"][episode_id]
    started = time.perf_counter()
    try:
        result = rollout(_WORKER["env"], _WORKER["agent"], episode, settings.max_steps)
        record = {
            "episode_id": episode_id,
            "scene_id": episode.scene_id,
            **score(result, episode, settings, default_threshold),
            "steps": result["steps"],
            "called_stop": result["called_stop"],
            "trajectory": [[round(p[0], 3), round(p[2], 3)] for p in result["positions"]],
            "seconds": round(time.perf_counter() - started, 3),
        }
        return {"ok": True, "record": record}
    except Exception as e:  # reported and retried by the parent, never dropped
        return {"ok": False, "episode_id": episode_id, "error": f"{type(e).__name__}: {e}"}


def _task(episode_id: str, settings: EvalSettings, default_threshold: float) -> dict[str, Any]:
    """What the pool pickles: a module-level name that looks ``_worker_run`` up when it runs."""
    return _worker_run(episode_id, settings, default_threshold)


# --------------------------------------------------------------------------- driver


def shard_episodes(episodes: list[Any], rank: int, world_size: int) -> list[Any]:
    """Shard by scene so each rank builds few houses; deterministic for a given split."""
    scenes = sorted({e.scene_id for e in episodes})
    mine = {s for i, s in enumerate(scenes) if i % world_size == rank}
    return [e for e in episodes if e.scene_id in mine]


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """Lines of a JSON-lines file; a torn last line (crash mid-write) is ignored."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _append_jsonl(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def evaluate(
    data_root: str | os.PathLike,
    split: str,
    out_dir: str | os.PathLike,
    spec: AgentSpec,
    *,
    workers: int = 1,
    settings: EvalSettings = EvalSettings(),
    env_kwargs: dict[str, Any] | None = None,
    rank: int | None = None,
    world_size: int | None = None,
    limit: int | None = None,
    languages: tuple[str, ...] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate ``spec`` on ``split``; returns (and writes) the aggregate of this rank's
    episodes, or of all ranks' once every rank's file is complete (rank 0 writes it).
    ``env_kwargs`` go to ``make_env`` (``name`` picks the ``ENVS`` entry, e.g. ``habitat`` with
    ``scenes_dir`` and ``task``); ``languages`` keeps only instructions in those languages
    (RxR-CE's ``LANGUAGES``)."""
    from finevln.datasets.reader import open_dataset
    from finevln.datasets.vlnce import default_success_distance

    rank = int(os.environ.get("RANK", 0)) if rank is None else rank
    world_size = int(os.environ.get("WORLD_SIZE", 1)) if world_size is None else world_size
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dataset = open_dataset(data_root, split)
    episodes = sorted(dataset.episodes, key=lambda e: (e.scene_id, e.episode_id))
    if languages:
        episodes = [e for e in episodes if e.language in set(languages)]
        if not episodes:
            found = sorted({e.language or "(none)" for e in dataset.episodes})
            raise ValueError(f"{data_root} split {split!r}: no episode in languages {', '.join(languages)}; "
                             f"languages found: {', '.join(found)}")
    if limit is not None:
        episodes = episodes[:limit]
    mine = shard_episodes(episodes, rank, world_size)
    results_path = out / f"episodes.rank{rank}.jsonl"
    threshold = float(default_success_distance(data_root))
    if settings.max_steps is None:
        from dataclasses import replace

        settings = replace(settings, max_steps=default_max_steps(data_root, split))
    check_resume_settings(out, rank, {
        "split": split, "agent": spec.kind, "checkpoint": spec.path, "detector_at_inference": spec.detector_at_inference,
        "max_steps": settings.max_steps, "success_distance": settings.success_distance or threshold,
        "exact_dtw": settings.exact_dtw, "env": dict(env_kwargs or {}).get("name", "miniworld"),
        "languages": sorted(languages or ())})
    previous = read_jsonl(results_path)
    if results_path.exists():  # drop a torn last line so new records start on a fresh line
        from finevln.core.io import atomic_write_text

        atomic_write_text(results_path, "".join(json.dumps(r) + "\n" for r in previous))
    done = {r["episode_id"] for r in previous}
    todo = [e.episode_id for e in mine if e.episode_id not in done]
    failures: dict[str, str] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(mine), initial=len(mine) - len(todo), desc=f"eval {split}", unit="ep", dynamic_ncols=True)
    attempts = {eid: 0 for eid in todo}
    # A crash breaks the whole pool, so it cannot say which episode was at fault: after one,
    # every unfinished episode runs alone in its own pool, where a crash is its own.
    isolate = False
    while todo:
        groups = [[eid] for eid in todo] if isolate else [list(todo)]
        todo = []
        for pending in groups:
            try:
                with ProcessPoolExecutor(
                    max_workers=max(1, min(workers, len(pending))),
                    initializer=_worker_init,
                    initargs=(str(data_root), split, spec, dict(env_kwargs or {})),
                ) as pool:
                    futures = {pool.submit(_task, eid, settings, threshold): eid for eid in pending}
                    for fut in as_completed(futures):
                        eid = futures[fut]
                        try:
                            res = fut.result()
                        except BrokenProcessPool:
                            raise
                        except Exception as e:  # pickling or worker-side failure
                            res = {"ok": False, "episode_id": eid, "error": f"{type(e).__name__}: {e}"}
                        if res["ok"]:
                            _append_jsonl(results_path, res["record"])
                            failures.pop(eid, None)
                            if bar is not None:
                                bar.update(1)
                        else:
                            attempts[eid] += 1
                            failures[eid] = res["error"]
                            if attempts[eid] <= settings.retries:
                                todo.append(eid)
            except BrokenProcessPool:
                finished = {r["episode_id"] for r in read_jsonl(results_path)}
                unfinished = [eid for eid in pending if eid not in finished and eid not in todo]
                if not isolate:
                    isolate = True  # nobody is charged yet: rerun each alone
                    todo.extend(unfinished)
                    continue
                for eid in unfinished:
                    attempts[eid] += 1
                    failures[eid] = "worker process crashed"
                    if attempts[eid] <= settings.retries:
                        todo.append(eid)
    if bar is not None:
        bar.close()
    failed_path = out / f"failed.rank{rank}.jsonl"
    finished = {r["episode_id"] for r in read_jsonl(results_path)}
    atomic_write_json(failed_path, [{"episode_id": k, "error": v} for k, v in failures.items() if k not in finished])
    rows = _gather(out, world_size) if rank == 0 else read_jsonl(results_path)
    summary = aggregate(rows)
    summary.update(
        split=split,
        agent=spec.kind,
        checkpoint=spec.path,
        detector_at_inference=spec.detector_at_inference,
        success_distance=settings.success_distance or threshold,
        max_steps=settings.max_steps,
        dtw="exact" if settings.exact_dtw else "fastdtw",
        env=dict(env_kwargs or {}).get("name", "miniworld"),
        episodes_expected=len(episodes) if rank == 0 else len(mine),
        episodes_failed=sum(len(_read_failed(out / f"failed.rank{r}.jsonl")) for r in range(world_size)) if rank == 0 else len(failures),
    )
    if rank == 0:
        atomic_write_json(out / "metrics.json", summary)
    return summary


def check_resume_settings(out: Path, rank: int, settings: dict[str, Any]) -> None:
    """Record what an evaluation in ``out`` is (agent, checkpoint, step limit, threshold, DTW,
    detector at inference) and refuse to continue one made with other settings, so a resumed
    progress file never mixes two kinds of rollouts. Directories from before this check (no
    record) are adopted."""
    path = out / f"settings.rank{rank}.json"
    if path.exists():
        old = json.loads(path.read_text())
        diffs = [f"{k}: {old.get(k)!r} there, {v!r} now" for k, v in settings.items() if k in old and old[k] != v]
        if diffs:
            raise ValueError(f"{out}: holds an evaluation made with other settings ({'; '.join(diffs)}); "
                             "use another output directory (--out) or delete it")
        if all(k in old for k in settings):
            return
    atomic_write_json(path, settings)


def _read_failed(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return []


def _gather(out: Path, world_size: int) -> list[dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    for r in range(world_size):
        for row in read_jsonl(out / f"episodes.rank{r}.jsonl"):
            rows[row["episode_id"]] = row
    return list(rows.values())


def aggregate(rows: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """Mean of each VLN-CE metric over the episodes actually evaluated (``metrics.aggregate``)."""
    from finevln.eval import metrics

    out: dict[str, Any] = metrics.aggregate(rows)
    out["episodes"] = int(out["episodes"])
    return out


def load_results(out_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """Per-episode records of every rank (with trajectories), for plots and reports."""
    out = Path(out_dir)
    rows: dict[str, dict[str, Any]] = {}
    for path in sorted(out.glob("episodes.rank*.jsonl")):
        for row in read_jsonl(path):
            rows[row["episode_id"]] = row
    return list(rows.values())

