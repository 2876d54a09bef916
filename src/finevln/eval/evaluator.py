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
from finevln.core.errors import FinevlnError, expected_error, one_line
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
    # test time even where the run's config feeds the learned no-box token there (the no-detector
    # variant, an older run); the compiled paper's default detects at every observation anyway.
    detector_at_inference: bool = False
    # a Qwen2.5-VL policy's model directory on this machine ("" = the one its config records)
    model_dir: str = ""

    def build(self, data_root: str, split: str) -> Agent:
        if self.kind == "checkpoint":
            from finevln.eval.agent import PolicyAgent

            return PolicyAgent.from_checkpoint(self.path, device=self.device, model_dir=self.model_dir or None,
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
    max_steps: int | None = None  # None: the data's (resolve_settings)
    success_distance: float | None = None  # None: the data's (resolve_settings)
    exact_dtw: bool = True  # InternNav uses exact DTW; VLN-CE defaults to fastdtw
    retries: int = 2

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if self.success_distance is not None and self.success_distance <= 0:
            raise ValueError(f"success_distance must be positive, got {self.success_distance}")


def resolve_settings(data_root: str | os.PathLike, split: str, settings: EvalSettings,
                     env_kwargs: dict[str, Any] | None = None) -> tuple[EvalSettings, str]:
    """``settings`` with the step limit and the success distance filled in, and where they come
    from: the command (what ``settings`` gives), the data root's ``dataset.json`` (``finevln
    generate`` writes it: ``default_max_steps``, ``default_success_distance``), or for
    ``--env habitat`` the task's settings (R2R-CE / RxR-CE: 3.0 m, 500 steps). Any other data
    root without ``dataset.json`` is refused naming it, unless the command gives both: another
    benchmark's defaults would change the numbers without a word."""
    from dataclasses import replace

    from finevln.datasets.vlnce import default_success_distance

    if settings.max_steps is not None and settings.success_distance is not None:
        return settings, "command"
    env = dict(env_kwargs or {})
    meta = Path(data_root) / "dataset.json"
    if meta.is_file():
        max_steps, success_distance, source = (default_max_steps(data_root, split),
                                               float(default_success_distance(data_root)), "dataset.json")
    elif env.get("name") == "habitat":
        from finevln.envs.habitat import task_config

        task = task_config(str(env.get("task", "r2r")),
                           **{k: v for k, v in env.items() if k not in ("name", "scenes_dir", "task")})
        max_steps, success_distance, source = task.max_steps, task.success_distance, f"habitat task {task.task}"
    else:
        raise FinevlnError(f"{meta}: missing, so the success distance and step limit this data was made for are "
                           "unknown; give both --success-distance and --max-steps (R2R-CE: 3.0 and 500), or "
                           "evaluate on a data root written by `finevln generate`")
    given = [name for name in ("max_steps", "success_distance") if getattr(settings, name) is not None]
    filled = replace(settings, max_steps=settings.max_steps or max_steps,
                     success_distance=settings.success_distance or success_distance)
    return filled, source + (f" ({', '.join(given)} from the command)" if given else "")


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


def _sha256_files(paths: Iterable[Path]) -> str:
    import hashlib

    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def evaluation_identity(data_root: str | os.PathLike, split: str, spec: AgentSpec, settings: EvalSettings,
                        success_distance: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything that determines an episode's numbers: the checkpoint's content (weights and
    config, not its path: a run given by a relative or an absolute path, or by its run or its
    checkpoint directory, is the same evaluation), the split's episode files, the step limit,
    the success distance, the DTW variant, the detector setting and ``extra`` (the environment,
    the language filter). Two evaluations with the
    same identity give the same per-episode records, so one may resume the other."""
    from finevln.train.checkpoint import CONFIG_FILE, MODEL_FILE, resolve_checkpoint

    from finevln.datasets.vlnce import locate_split

    try:  # finevln's layout, or VLN-CE's own R2R-CE / RxR-CE files
        data_files = [p for p in locate_split(data_root, split) if p.exists()]
    except FileNotFoundError:  # InternData-N1 trajectories without episode files
        data_files = []
    identity = {"split": split, "agent": spec.kind, "data_sha256": _sha256_files(data_files)}
    if spec.kind == "checkpoint":
        ckpt = resolve_checkpoint(spec.path)
        identity["checkpoint_sha256"] = _sha256_files([ckpt / MODEL_FILE, ckpt / CONFIG_FILE])
    identity.update(detector_at_inference=spec.detector_at_inference, max_steps=settings.max_steps,
                    success_distance=success_distance, exact_dtw=settings.exact_dtw)
    identity.update(extra or {})
    return identity


def _evaluate(data_root, split, out: Path, spec: AgentSpec, *, workers, settings, env_kwargs, rank, world_size,
              limit, languages, progress) -> dict[str, Any]:
    from finevln.datasets.reader import open_dataset

    world_size = int(os.environ.get("WORLD_SIZE", 1)) if world_size is None else world_size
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
    if limit:
        episodes = episodes[:limit]
    mine = shard_episodes(episodes, rank, world_size)
    results_path = out / f"episodes.rank{rank}.jsonl"
    settings, settings_from = resolve_settings(data_root, split, settings, env_kwargs)
    threshold = float(settings.success_distance)
    if spec.kind == "checkpoint":
        # once, here, before any worker starts and before the identity is recorded: weights that
        # do not fit their config are one clear error (naming missing / unexpected keys), not
        # every worker crashing in turn, and leave nothing behind
        from finevln.eval.agent import check_checkpoint

        check_checkpoint(spec.path, spec.model_dir or None)
    identity = evaluation_identity(data_root, split, spec, settings, threshold, {
        "env": dict(env_kwargs or {}).get("name", "miniworld"), "languages": sorted(languages or ())})
    check_resume_settings(out, rank, identity)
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
                        except AgentSetupError:
                            pool.shutdown(wait=False, cancel_futures=True)
                            if bar is not None:
                                bar.close()
                            raise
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
    # exactly the episodes this evaluation selects: rows another selection left in the
    # directory (a full run before a --limit run) are not counted
    selected = [e.episode_id for e in (episodes if rank == 0 else mine)]
    by_id = {r["episode_id"]: r for r in (_gather(out, world_size) if rank == 0 else read_jsonl(results_path))}
    rows = [by_id[eid] for eid in selected if eid in by_id]
    missing = [eid for eid in selected if eid not in by_id]
    summary = aggregate(rows)
    summary.update(
        identity=identity,
        limit=int(limit or 0),
        episodes_missing=missing,
        split=split,
        agent=spec.kind,
        checkpoint=spec.path,
        detector_at_inference=spec.detector_at_inference,
        success_distance=threshold,
        max_steps=settings.max_steps,
        settings_from=settings_from,
        dtw="exact" if settings.exact_dtw else "fastdtw",
        env=dict(env_kwargs or {}).get("name", "miniworld"),
        episodes_expected=len(selected),
        episodes_failed=sum(len(_read_failed(out / f"failed.rank{r}.jsonl")) for r in range(world_size)) if rank == 0 else len(failures),
    )
    if rank == 0:
        atomic_write_json(out / "metrics.json", summary)
    return summary


def check_resume_settings(out: Path, rank: int, identity: dict[str, Any]) -> None:
    """Record the identity (``evaluation_identity``) of the evaluation in ``out`` and refuse to
    continue one with another identity, naming the differing fields, so a resumed progress
    file never mixes two kinds of rollouts or two data sets. The episode selection (``limit``)
    is deliberately not part of this check: an episode's record does not depend on which other
    episodes are selected, so ``--limit 2`` after a full run reuses its first two records (and
    the summary covers those two only). A record from before content identities (it names the
    checkpoint by path and not the data) cannot be verified and is refused."""
    path = out / f"settings.rank{rank}.json"
    # an identity without a result (left by an evaluation that stopped before its first episode)
    # holds nothing to protect: it is replaced
    if any(read_jsonl(p) for p in out.glob("episodes.rank*.jsonl")):
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = {}
        unverifiable = [k for k in ("data_sha256", "checkpoint_sha256") if k in identity and k not in old]
        if unverifiable:
            raise ValueError(f"{out}: holds episode results whose {' and '.join(unverifiable)} were not recorded "
                             "(made by an older finevln or with a lost settings file), so they cannot be checked "
                             "against this evaluation; use another output directory (--out) or delete it")
        diffs = [f"{k}: {old.get(k)!r} there, {v!r} now" for k, v in identity.items() if old.get(k) != v]
        if diffs:
            raise ValueError(f"{out}: holds an evaluation with another identity ({'; '.join(diffs)}); "
                             "use another output directory (--out) or delete it")
        return
    atomic_write_json(path, identity)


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

