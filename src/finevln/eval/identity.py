"""What an evaluation is: its settings (``EvalSettings``, the step limit and the success
distance filled in from the data by ``resolve_settings``) and its identity (``evaluation_identity``:
everything that determines an episode's numbers), recorded in ``<out>/settings.rank<r>.json`` so
a rerun resumes only an evaluation with the same identity (``check_resume_settings``)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from finevln.core.errors import FinevlnError
from finevln.core.io import atomic_write_json, read_progress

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


def _sha256_files(paths: Iterable[Path]) -> str:
    import hashlib

    h = hashlib.sha256()
    for path in paths:
        h.update(path.name.encode() + b"\0")
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def evaluation_identity(data_root: str | os.PathLike, split: str, spec: Any, settings: EvalSettings,
                        success_distance: float, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything that determines an episode's numbers when ``spec`` (the evaluator's
    ``AgentSpec``) plays the split: the checkpoint's content (weights and
    config, not its path: a run given by a relative or an absolute path, or by its run or its
    checkpoint directory, is the same evaluation), the split's episode files, the step limit,
    the success distance, the DTW variant, the detector setting, the stop threshold where one is
    set and ``extra`` (the environment, the language filter). Two evaluations with the same
    identity give the same per-episode records, so one may resume the other."""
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
    if spec.stop_threshold is not None:  # absent otherwise: earlier identities stay valid
        identity["stop_threshold"] = float(spec.stop_threshold)
    identity.update(extra or {})
    return identity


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
    if any(read_progress(p) for p in out.glob("episodes.rank*.jsonl")):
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
