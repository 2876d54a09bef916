"""Parallel, resumable evaluation of an agent in a NavEnv over a split: the rollout of one
episode, its score, and ``evaluate()`` over a split.

Each worker process owns one environment (MiniWorld shares GL state inside a process) and
one agent, built once by ``AgentSpec.build()``. Episodes are sharded across torchrun ranks
(by scene, as InternNav does), then spread over the worker processes of each rank by the
crash-isolating pool (``finevln.eval.pool``: a crashed worker's episodes are retried, whatever
still fails is written to ``failed.rank<r>.jsonl`` and counted in the aggregate, never silently
dropped).

Resumption: every finished episode is appended as one JSON line (flushed and fsynced) to
``<out>/episodes.rank<r>.jsonl``; a rerun skips the episode ids already there (a torn last
line from a crash is ignored and the episode redone), provided the evaluation has the same
identity (``finevln.eval.identity``: the settings, the checkpoint's and the data's content).
The episode count in every table is the number of episodes actually evaluated.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Protocol

import numpy as np

from finevln.core.actions import Action, Observation
from finevln.core.errors import FinevlnError, expected_error, one_line
from finevln.core.io import append_jsonl, atomic_write_json, read_progress
from finevln.eval.identity import (EMBEDDED_MAX_STEPS, VLNCE_MAX_STEPS, EvalSettings, check_resume_settings,
                                   default_max_steps, evaluation_identity, resolve_settings)
from finevln.eval.pool import count_failed, run_isolated, write_failed

# the settings and identity names are imported from here by the CLI, the server and the tests
__all__ = ["EMBEDDED_MAX_STEPS", "VLNCE_MAX_STEPS", "Agent", "AgentSetupError", "AgentSpec", "EvalSettings",
           "ExpertAgent", "aggregate", "check_resume_settings", "default_max_steps", "evaluate",
           "evaluation_identity", "load_results", "read_progress", "resolve_settings", "rollout", "score",
           "shard_episodes"]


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
    # test time even where the run's config feeds the learned no-box token there (the no-detector
    # variant, an older run); the compiled paper's default detects at every observation anyway.
    detector_at_inference: bool = False
    # STOP above this probability instead of the head's own rule (--stop-threshold; None = the head's)
    stop_threshold: float | None = None
    # a Qwen2.5-VL policy's model directory on this machine ("" = the one its config records)
    model_dir: str = ""

    def build(self, data_root: str, split: str) -> Agent:
        if self.kind == "checkpoint":
            from finevln.eval.agent import PolicyAgent

            return PolicyAgent.from_checkpoint(self.path, device=self.device, model_dir=self.model_dir or None,
                                               detector_at_inference=self.detector_at_inference,
                                               stop_threshold=self.stop_threshold)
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


# --------------------------------------------------------------------------- one episode in a worker

_WORKER: dict[str, Any] = {}


class AgentSetupError(FinevlnError):
    """A worker could not build its environment or agent (a file the run's config names is
    missing here, ...). Every episode would fail the same way, so the evaluation stops once with
    this message before any episode is marked failed."""


def _worker_init(data_root: str, split: str, spec: AgentSpec, env_kwargs: dict[str, Any]) -> None:
    import torch

    torch.set_num_threads(1)
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env

    try:
        _WORKER["dataset"] = open_dataset(data_root, split)
        _WORKER["episodes"] = {e.episode_id: e for e in _WORKER["dataset"].episodes}
        _WORKER["env"] = make_env(data_root, **env_kwargs)
        _WORKER["agent"] = spec.build(data_root, split)
    except Exception as e:  # an initializer's error only breaks the pool: the first task reports it
        _WORKER["setup_error"] = e


def _setup_error_message(e: BaseException) -> str:
    what = one_line(e) if expected_error(e) else f"{type(e).__name__}: {one_line(e)}"
    return f"{what} (while a worker built its agent; no episode was run; --debug shows where)"


def _worker_run(episode_id: str, settings: EvalSettings, default_threshold: float) -> dict[str, Any]:
    if "setup_error" in _WORKER:
        error = _WORKER["setup_error"]
        raise AgentSetupError(_setup_error_message(error)) from error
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
            # what it did at each step (discrete: the action ids; continuous: [forward_m, turn_rad] or "stop")
            "actions": result["actions"],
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
    wait: bool = False,
) -> dict[str, Any]:
    """Evaluate ``spec`` on ``split``; returns (and writes) the aggregate of this rank's
    episodes, or of all ranks' once every rank's file is complete (rank 0 writes it).

    ``limit``: the first N episodes (sorted by scene, id); None or 0 = all (0 means "no limit"
    in every command). The aggregate covers exactly the selected episodes: ``episodes`` equals
    ``episodes_expected`` unless some have no result, which ``episodes_missing`` lists. The
    output directory is locked while this runs (``wait``: wait for another holder).

    ``env_kwargs`` go to ``make_env`` (``name`` picks the ``ENVS`` entry, e.g. ``habitat`` with
    ``scenes_dir`` and ``task``); ``languages`` keeps only instructions in those languages
    (RxR-CE's ``LANGUAGES``)."""
    from finevln.core.locks import output_lock, rank_lock_name

    rank = int(os.environ.get("RANK", 0)) if rank is None else rank
    out = Path(out_dir)
    with output_lock(out, f"finevln eval {split} (rank {rank})", wait=wait, name=rank_lock_name(rank), log=print):
        return _evaluate(data_root, split, out, spec, workers=workers, settings=settings, env_kwargs=env_kwargs,
                         rank=rank, world_size=world_size, limit=limit, languages=languages, progress=progress)


def _select_episodes(data_root, split: str, limit: int | None, languages: tuple[str, ...] | None) -> list[Any]:
    """The split's episodes sorted by (scene, id), in ``languages`` only, the first ``limit``."""
    from finevln.datasets.reader import open_dataset

    if limit is not None and limit < 0:
        raise ValueError(f"limit must be >= 0 (0 = every episode), got {limit}")
    dataset = open_dataset(data_root, split)
    episodes = sorted(dataset.episodes, key=lambda e: (e.scene_id, e.episode_id))
    if languages:
        episodes = [e for e in episodes if e.language in set(languages)]
        if not episodes:
            found = sorted({e.language or "(none)" for e in dataset.episodes})
            raise ValueError(f"{data_root} split {split!r}: no episode in languages {', '.join(languages)}; "
                             f"languages found: {', '.join(found)}")
    return episodes[:limit] if limit else episodes


def _finished_episodes(results_path: Path) -> set[str]:
    """The episode ids ``results_path`` holds; a torn last line is dropped so new records start
    on a fresh line."""
    previous = read_progress(results_path)
    if results_path.exists():
        from finevln.core.io import atomic_write_text

        atomic_write_text(results_path, "".join(json.dumps(r) + "\n" for r in previous))
    return {r["episode_id"] for r in previous}


def _evaluate(data_root, split, out: Path, spec: AgentSpec, *, workers, settings, env_kwargs, rank, world_size,
              limit, languages, progress) -> dict[str, Any]:
    world_size = int(os.environ.get("WORLD_SIZE", 1)) if world_size is None else world_size
    episodes = _select_episodes(data_root, split, limit, languages)
    mine = shard_episodes(episodes, rank, world_size)
    results_path = out / f"episodes.rank{rank}.jsonl"
    settings, settings_from = resolve_settings(data_root, split, settings, env_kwargs)
    threshold = float(settings.success_distance)
    env_name = dict(env_kwargs or {}).get("name", "miniworld")
    if spec.kind == "checkpoint":
        # once, here, before any worker starts and before the identity is recorded: weights that
        # do not fit their config are one clear error (naming missing / unexpected keys), not
        # every worker crashing in turn, and leave nothing behind
        from finevln.eval.agent import check_checkpoint

        check_checkpoint(spec.path, spec.model_dir or None)
    identity = evaluation_identity(data_root, split, spec, settings, threshold,
                                   {"env": env_name, "languages": sorted(languages or ())})
    check_resume_settings(out, rank, identity)
    done = _finished_episodes(results_path)
    todo = [e.episode_id for e in mine if e.episode_id not in done]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(mine), initial=len(mine) - len(todo), desc=f"eval {split}", unit="ep", dynamic_ncols=True)

    def record(episode_id: str, row: dict[str, Any]) -> None:
        append_jsonl(results_path, row)
        if bar is not None:
            bar.update(1)

    try:
        failures = run_isolated(todo, _task, (settings, threshold), initializer=_worker_init,
                                initargs=(str(data_root), split, spec, dict(env_kwargs or {})), workers=workers,
                                retries=settings.retries, on_done=record, fatal=(AgentSetupError,))
    finally:
        if bar is not None:
            bar.close()
    write_failed(out, rank, failures)
    # exactly the episodes this evaluation selects: rows another selection left in the
    # directory (a full run before a --limit run) are not counted
    selected = [e.episode_id for e in (episodes if rank == 0 else mine)]
    by_id = {r["episode_id"]: r for r in (_gather(out, world_size) if rank == 0 else read_progress(results_path))}
    summary = aggregate([by_id[eid] for eid in selected if eid in by_id])
    summary.update(
        identity=identity,
        limit=int(limit or 0),
        episodes_missing=[eid for eid in selected if eid not in by_id],
        split=split,
        agent=spec.kind,
        checkpoint=spec.path,
        detector_at_inference=spec.detector_at_inference,
        stop_threshold=spec.stop_threshold,
        success_distance=threshold,
        max_steps=settings.max_steps,
        settings_from=settings_from,
        dtw="exact" if settings.exact_dtw else "fastdtw",
        env=env_name,
        episodes_expected=len(selected),
        episodes_failed=count_failed(out, world_size) if rank == 0 else len(failures),
    )
    if rank == 0:
        atomic_write_json(out / "metrics.json", summary)
    return summary


def _gather(out: Path, world_size: int) -> list[dict[str, Any]]:
    rows: dict[str, dict[str, Any]] = {}
    for r in range(world_size):
        for row in read_progress(out / f"episodes.rank{r}.jsonl"):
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
        for row in read_progress(path):
            rows[row["episode_id"]] = row
    return list(rows.values())

