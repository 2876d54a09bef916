"""Helpers of the DAgger tests (tests/train/dagger/) on the tiny preset: configs, the learner of a
checkpoint, replaying a rollout with a fresh env and expert, and data folders byte for byte."""

from __future__ import annotations

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def tiny_cfg(root: Path, out: Path, *extra: str):
    from finevln.cli.demo import TINY_OVERRIDES
    from finevln.train.config import load_experiment

    return load_experiment(REPO / "experiments" / "base_discrete.yaml",
                           [*TINY_OVERRIDES, f"data.root={root}", "grounding.pretrain=false", "grounding.cotrain_weight=0",
                            "train.progress=false", f"output_dir={out}", *extra])


def learner_of(checkpoint: Path):
    from finevln.eval.agent import PolicyAgent

    return PolicyAgent.from_checkpoint(checkpoint)


def files_of(folder: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path -> bytes), without locks and ``skip`` names."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*"))
            if p.is_file() and p.name not in (".finevln.lock", *skip)}


class Replay:
    """A fresh env and expert that replay a rollout's executed actions from the episode start,
    giving the expert's own decision at every recorded frame (what its label must be)."""

    def __init__(self, data_root: Path) -> None:
        import json

        from finevln.core.config import from_dict
        from finevln.datasets.reader import open_dataset
        from finevln.envs import make_env
        from finevln.envs.miniworld.generate import GenerateConfig, plan_units

        raw = json.loads((Path(data_root) / "generate_config.json").read_text())
        self.generation = from_dict(GenerateConfig, raw.get("config", raw))
        self.units = {u.episode_id: u for u in plan_units(self.generation)}
        self.source = open_dataset(data_root, "train")
        self.env = make_env(data_root, width=self.generation.width, height=self.generation.height, max_steps=10_000)

    def start(self, episode_id: str):
        from finevln.envs.miniworld.expert import Expert
        from finevln.envs.miniworld.generate_worker import make_planner, recorded_route

        episode = self.source.episode(episode_id)
        planner = make_planner(self.env.scene(episode.scene_id), self.generation)
        route = recorded_route(self.units[episode_id], planner, self.generation, self.source.route(episode_id),
                               episode.landmark_ids)
        expert = Expert(self.env, planner.grid)
        obs = self.env.reset(episode)
        return expert, route, expert.start(route, obs)

    def check_pose(self, demo, t: int) -> None:
        assert np.array_equal(self.env.position, demo.positions[t]) and self.env.yaw == demo.yaws[t], \
            f"frame {t}: the recorded pose is not where the executed actions lead"

    def close(self) -> None:
        self.env.close()
