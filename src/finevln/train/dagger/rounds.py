"""DAgger's rounds as ``finevln train`` runs them (``dagger.rounds`` > 0; docs/dagger.md).

Round 0 is the run without DAgger: the budget's demonstrations, its own schedule. Round i >= 1:

1. rolls the policy of round i - 1 through the same training episodes (``data.py``, ``rollout.py``:
   the expert acts with probability beta ** i, the learner otherwise, the expert labels every frame);
2. prepares the rollouts with the prepare pipeline and the config of the demonstrations' store
   (FINE's future supervision along the executed path, counterfactuals from the simulator);
3. trains ``updates_per_round`` steps on the aggregate (the demonstrations and every round so far)
   from round i - 1's weights and optimiser state (Adam's moments carry over, as VLN-CE keeps one
   optimiser for all its iterations); the learning-rate warm-up and cosine, and FINE's two phases
   (aux-weighted first half, action-weighted second half, counterfactual negatives in the second),
   start afresh each round, so every round is a complete FINE schedule on its data.

Layout: ``<run>/dagger/round_<i>/{rollouts, prepared, train}`` (round 0: ``train`` only) and
``<run>/dagger/rounds.json``; the last round's final checkpoint is copied to ``<run>/checkpoints``
so ``finevln eval <run>``, export and the experiment runner read the DAgger policy. Every stage
resumes: finished rollouts and prepared episodes are kept, training resumes from its checkpoint.
Nothing depends on the method: baseline and FINE of a budget get the same rounds, seeds, episodes
and update counts (their rollouts differ only where their policies act differently).
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from finevln.core.config import from_dict, to_dict
from finevln.core.io import atomic_write_json, read_json, sha256_file
from finevln.train.config import ExperimentConfig, with_absolute_paths
from finevln.train.dagger.data import collect_round, simulator_config
from finevln.train.dagger.rollout import RolloutSettings

ROUNDS_FILE = "rounds.json"


class Clock:
    """Wall and CPU seconds (this process) of each stage, as rounds.json records them: the CPU
    time says what a stage costs on a machine shared with other work, where the wall time does not."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.time(), time.process_time()

    def lap(self, stage: str) -> dict[str, float]:
        wall, cpu = time.time(), time.process_time()
        out = {f"{stage}_s": round(wall - self.wall, 1), f"{stage}_cpu_s": round(cpu - self.cpu, 1)}
        self.wall, self.cpu = wall, cpu
        return out


def round_dir(run_dir: Path, index: int) -> Path:
    return Path(run_dir) / "dagger" / f"round_{index:02d}"


class AggregateDataset:
    """The demonstrations' store and the rounds' stores so far as one ``NavDataset``: samples
    in that order, the first part's collate, the summed action histogram."""

    def __init__(self, parts: list[Any]) -> None:
        self.parts = list(parts)
        first = self.parts[0]
        self.dims = first.dims
        self.landmark_parser = getattr(first, "landmark_parser", "gt")
        if getattr(first, "frame_encoder", None):
            self.frame_encoder = first.frame_encoder
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _locate(self, index: int) -> tuple[Any, int]:
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return self.parts[k], int(index - self.offsets[k])

    def __getitem__(self, index: int) -> Any:
        part, i = self._locate(index)
        return part[i]

    def target_sample(self, index: int) -> Any:
        part, i = self._locate(index)
        return part.target_sample(i) if hasattr(part, "target_sample") else part[i]

    def collate(self, samples: list[Any]) -> Any:
        return self.parts[0].collate(samples)

    def action_counts(self) -> torch.Tensor:
        return sum((p.action_counts() for p in self.parts[1:]), self.parts[0].action_counts())


def round_store(cfg: ExperimentConfig, directory: Path, demonstrations: Any) -> Any:
    """A round's prepared rollouts as training reads the demonstrations' store: the same
    sample settings, target provider and instructions (``data.instruction``), each episode's ``episode_index`` its demonstration's
    (an anchor's rollout and demonstration are one episode for L_imp's negatives)."""
    from finevln.train.sources.demos import StoreDataset, store_sample_kwargs
    from finevln.train.sources.store import PreparedDataset

    prepared = demonstrations.prepared
    kw = store_sample_kwargs(cfg)
    if prepared.targets == "frames":
        kw["targets"] = "frames"
    return StoreDataset(PreparedDataset(directory, cfg.data.split, global_index=prepared.global_index, **kw),
                        demonstrations.provider, demonstrations.instructions)


def prepare_round(cfg: ExperimentConfig, rollouts: Path, out: Path, components: Callable[[], tuple[Any, Any]]) -> dict:
    """The round's rollouts into a store with the prepare pipeline and the config of the
    demonstrations' store (resumable; nothing is redone once its manifest exists)."""
    from finevln.datasets.reader import open_dataset
    from finevln.prepare.pipeline import prepare_split
    from finevln.prepare.store import SplitStore

    if SplitStore(out, cfg.data.split).manifest_path.is_file():
        return read_json(SplitStore(out, cfg.data.split).manifest_path)["counts"]
    config, comps = components()
    report = prepare_split(open_dataset(rollouts, cfg.data.split), out, cfg.data.split, config, comps,
                           data_root=rollouts, progress=cfg.train.progress)
    if report.manifest is None:
        raise RuntimeError(f"{out}: the round's store is incomplete after preparing it")
    return report.manifest["counts"]


def rollout_settings(cfg: ExperimentConfig, index: int) -> RolloutSettings:
    """The expert's plan length per frame: the head's chunk (the discrete head's C actions, the
    continuous head's C waypoints) and, for the continuous head, the counterfactual horizon H
    (its counterfactuals follow the expert's plan: a continuous move has no action to flip)."""
    from finevln.core.config import ConfigError
    from finevln.prepare.counterfactuals import CounterfactualConfig

    if cfg.backbone.name not in ("discrete", "continuous"):
        raise ConfigError(f"dagger.rounds > 0: the learner acts through the embedded heads (discrete, continuous); "
                          f"backbone.name={cfg.backbone.name} is not one")
    continuous = cfg.backbone.name == "continuous"
    lookahead = max(cfg.chunk, CounterfactualConfig().horizon) if continuous else cfg.chunk
    return RolloutSettings(expert_probability=cfg.dagger.expert_probability(index), learner=cfg.dagger.learner,
                           lookahead=lookahead, waypoints=cfg.chunk if continuous else 0)


def train_dagger(cfg: ExperimentConfig, make_learner: Callable[[Path], Any], *, resume: bool = True,
                 wait: bool = False, log: Callable[[str], None] = print) -> Any:
    """Round 0, then ``dagger.rounds`` rounds (module docstring). ``make_learner(checkpoint)``:
    the agent of a checkpoint as it acts at evaluation (``PolicyAgent.from_checkpoint``; the
    training layer does not build agents). Returns the last round's ``TrainResult`` with the
    published checkpoint."""
    from finevln.core.locks import output_lock
    from finevln.train.loop import TrainResult, train
    from finevln.train.sources import build_datasets

    import os

    from finevln.core.config import ConfigError

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ConfigError("dagger.rounds > 0 runs in one process (its rollouts drive one simulator); run finevln train "
                          "without torchrun")
    cfg = with_absolute_paths(cfg)
    simulator_config(cfg.data.root)  # refuse a data root without the simulator before any training
    settings = [rollout_settings(cfg, i) for i in range(1, cfg.dagger.rounds + 1)]
    run_dir = cfg.run_dir()
    summary: dict[str, Any] = {"config": to_dict(cfg.dagger), "rounds": []}
    with output_lock(run_dir / "dagger", f"finevln train {cfg.name} (dagger)", wait=wait, log=log):
        clock = Clock()
        result = train(replace(cfg, output_dir=str(round_dir(run_dir, 0) / "train")), resume=resume)
        summary["rounds"].append({"round": 0, "expert_probability": 1.0, "steps": result.steps,
                                  "checkpoint": str(result.checkpoint), **clock.lap("train")})
        updates = cfg.dagger.updates_per_round or result.steps
        demonstrations, val = build_datasets(cfg)
        parts = [demonstrations]
        episode_ids = demonstrations.prepared.episode_ids  # exactly round 0's (the budget, as prepared)
        cache: dict[str, Any] = {}
        for index, setting in enumerate(settings, start=1):
            here = round_dir(run_dir, index)
            learner_ckpt = Path(result.checkpoint)
            identity = {"round": index, "settings": to_dict(setting), "train_seed": cfg.train.seed,
                        "max_steps_factor": cfg.dagger.max_steps_factor, "episodes": episode_ids,
                        # the policy that acts (none at beta ** i = 1: the rollouts are the expert's)
                        "learner_checkpoint_sha256": sha256_file(learner_ckpt / "model.safetensors")
                        if setting.expert_probability < 1.0 else None}
            clock = Clock()
            rolled = collect_round(here / "rollouts", Path(cfg.data.root), cfg.data.split, episode_ids, setting, identity,
                                   train_seed=cfg.train.seed, round_index=index,
                                   max_steps_factor=cfg.dagger.max_steps_factor,
                                   learner=lambda: make_learner(learner_ckpt), progress=cfg.train.progress)
            times = clock.lap("rollout")
            prepared = prepare_round(cfg, here / "rollouts", here / "prepared",
                                     lambda: cache.setdefault("components", prepare_components(cfg)))
            times.update(clock.lap("prepare"))
            parts.append(round_store(cfg, here / "prepared", demonstrations))
            round_cfg = replace(cfg, output_dir=str(here / "train"), train=replace(cfg.train, steps=updates))
            result = train(round_cfg, datasets=(AggregateDataset(parts), val), resume=resume, init_from=learner_ckpt)
            summary["rounds"].append({
                "round": index, "expert_probability": setting.expert_probability, "steps": result.steps,
                "train_samples": int(sum(len(p) for p in parts)), "rollouts": rolled, "prepared": prepared,
                "checkpoint": str(result.checkpoint), **times, **clock.lap("train")})
        published = publish(run_dir, Path(result.checkpoint), summary)
        log(f"dagger: {cfg.dagger.rounds} rounds done; the policy is {published}")
    return TrainResult(run_dir=run_dir, steps=result.steps, checkpoint=published, last=result.last, eval=result.eval)


def prepare_components(cfg: ExperimentConfig) -> tuple[Any, Any]:
    """The demonstrations' store's prepare config and its plug-ins (parser, detector, teachers,
    the simulator as world model), built once for every round."""
    from finevln.prepare.pipeline import PrepareConfig, build_components
    from finevln.prepare.store import SplitStore

    raw = read_json(SplitStore(cfg.data.store_dir(), cfg.data.split).config_path)["config"]
    config = from_dict(PrepareConfig, raw, "prepare")
    return config, build_components(config, cfg.data.root)


def with_earlier_times(path: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """``summary`` with each round's stage seconds summed over the invocations that worked on it
    (a resumed round adds what was left; a finished one adds its few seconds of checking)."""
    if not path.is_file():
        return summary
    earlier = {r["round"]: r for r in read_json(path).get("rounds", [])}
    rounds = []
    for entry in summary["rounds"]:
        before = earlier.get(entry["round"], {})
        rounds.append({k: round(v + before[k], 1) if k.endswith("_s") and k in before else v for k, v in entry.items()})
    return {**summary, "rounds": rounds}


def publish(run_dir: Path, checkpoint: Path, summary: dict[str, Any]) -> Path:
    """The last round's final checkpoint copied to ``<run>/checkpoints`` (the pointer written
    last), its run.json beside it with the rounds, and ``<run>/dagger/rounds.json``."""
    from finevln.train.checkpoint import LATEST, checkpoint_dir

    atomic_write_json(run_dir / "dagger" / ROUNDS_FILE, with_earlier_times(run_dir / "dagger" / ROUNDS_FILE, summary))
    total = sum(r["steps"] for r in summary["rounds"])
    target = checkpoint_dir(run_dir) / f"step_{total:08d}"
    if not (target / "model.safetensors").is_file() or \
            sha256_file(target / "model.safetensors") != sha256_file(checkpoint / "model.safetensors"):
        partial = target.with_name(f".{target.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)
        shutil.copytree(checkpoint, partial)
        shutil.rmtree(target, ignore_errors=True)
        partial.rename(target)
    atomic_write_json(checkpoint_dir(run_dir) / LATEST, {"step": total, "path": target.name})
    run_json = checkpoint.parent.parent / "run.json"
    if run_json.is_file():
        atomic_write_json(run_dir / "run.json", {**read_json(run_json), "dagger": summary})
    else:
        print(f"dagger: {run_json} is missing; {run_dir / 'run.json'} not written", file=sys.stderr)
    return target
