"""Cases for the contract tests (tests/contracts/): one small, fast configuration per table
entry. A new entry of ``BACKBONES``, ``ENVS`` or ``WORLD_MODELS`` must add its case here; the
contract tests fail for an entry that has none (so adding an entry adds its tests)."""

from __future__ import annotations

import atexit
import functools
import importlib.util
import os
import shutil
import tempfile

import numpy as np
import pytest
import torch

from finevln.backbones.config import (BackboneConfig, DiscreteHeadConfig, NavilaConfig, QwenVLConfig, TrajectoryHeadConfig,
                                      VLMConfig)
from finevln.core.batch import DataDims
from finevln.core.episodes import Episode

DIMS = DataDims(feature_dim=16, grid_hw=(4, 4), text_dim=16, semantic_dim=16, geometric_dim=4, num_slots=3,
                history_frames=2, chunk=4, has_fine_targets=True)


def _tiny_vlm() -> VLMConfig:
    return VLMConfig(hidden_size=32, num_layers=2, num_heads=4, history_frames=2, history_tokens=1,
                     text_embedding="learned", vocab_size=30522, max_instruction_tokens=32)


@functools.lru_cache(maxsize=1)
def tiny_qwen_dir() -> str:
    """A tiny random Qwen2.5-VL model directory (Hugging Face layout), written once per process;
    its vision width is DIMS.feature_dim so it reads the contract's f_enc features."""
    from finevln.backbones.qwen2_5_vl.tiny import write_tiny_model

    path = tempfile.mkdtemp(prefix="finevln_tiny_qwen_")
    atexit.register(shutil.rmtree, path, True)
    return str(write_tiny_model(path, vision_width=DIMS.feature_dim))


def tiny_qwen(name: str, **qwen) -> BackboneConfig:
    return BackboneConfig(name=name, vlm=VLMConfig(history_frames=DIMS.history_frames, max_instruction_tokens=32),
                          qwen=QwenVLConfig(model_dir=tiny_qwen_dir(), **qwen),
                          continuous=TrajectoryHeadConfig(chunk=4, width=32, cond_dim=32, layers=1))


@functools.lru_cache(maxsize=1)
def tiny_navila_dir() -> str:
    """A tiny random NaVILA checkpoint folder (VILA layout: config.json, llm/, vision_tower/,
    mm_projector/; a 2-layer Llama, a 2-layer SigLIP at 56 px = the contract's 4 x 4 grid of width
    DIMS.feature_dim), written once per process."""
    from finevln.backbones.navila.tiny import write_tiny_checkpoint

    path = tempfile.mkdtemp(prefix="finevln_tiny_navila_")
    atexit.register(shutil.rmtree, path, True)
    return str(write_tiny_checkpoint(path, vision_width=DIMS.feature_dim))


def tiny_navila(**navila) -> BackboneConfig:
    """The NaVILA backbone on the tiny checkpoint; the top SigLIP layer below the selected one trains
    (tuned_vision_layers=1), so the "vision" group is not empty."""
    navila = {"tuned_vision_layers": 1, **navila}
    return BackboneConfig(name="navila", vlm=VLMConfig(history_frames=DIMS.history_frames, max_instruction_tokens=32),
                          navila=NavilaConfig(model_dir=tiny_navila_dir(), **navila))


# backbone name -> a tiny BackboneConfig
BACKBONE_CASES = {
    "discrete": lambda: BackboneConfig(name="discrete", vlm=_tiny_vlm(),
                                       discrete=DiscreteHeadConfig(chunk_size=1, rebalance="none")),
    "continuous": lambda: BackboneConfig(name="continuous", vlm=_tiny_vlm(),
                                         continuous=TrajectoryHeadConfig(chunk=4, width=32, cond_dim=32, layers=1)),
    "qwen2_5_vl_dualvln": lambda: tiny_qwen("qwen2_5_vl_dualvln"),
    "qwen2_5_vl_text": lambda: tiny_qwen("qwen2_5_vl_text"),
    "navila": lambda: tiny_navila(),
}


def miniworld_case(tmp_path):
    """(env, episode) in a small generated house saved under a data root."""
    from finevln.datasets.scenes import save_scene
    from finevln.envs import make_env
    from finevln.envs.miniworld.grid import OccupancyGrid
    from finevln.envs.miniworld.houses import HouseConfig, generate_house

    house = generate_house("contract_house", seed=7, cfg=HouseConfig(min_rooms=2, max_rooms=2, min_landmarks=4,
                                                                        max_landmarks=4))
    save_scene(tmp_path, house)
    cells = OccupancyGrid.build(house, margin=0.2).free_cells()
    start, goal = cells[len(cells) // 3], cells[-1]
    episode = Episode(episode_id="c0", trajectory_id="c0", scene_id=house.scene_id, split="test",
                      instruction="walk to the far room and stop", start_position=(float(start[0]), 0.0, float(start[1])),
                      start_yaw=0.3, goal_position=(float(goal[0]), 0.0, float(goal[1])), goal_radius=1.5,
                      reference_path=((float(start[0]), 0.0, float(start[1])), (float(goal[0]), 0.0, float(goal[1]))),
                      geodesic_distance=0.0)
    return make_env(tmp_path, name="miniworld", width=64, height=64), episode


def habitat_available() -> str | None:
    """None when a Habitat case can run, else why not."""
    from finevln.envs.habitat.config import habitat_sim_available

    if not habitat_sim_available():
        return ("habitat-sim is not importable here (conda-only, no Linux wheel on PyPI); the Habitat env is "
                "checked by its pure-part tests (tests/envs/test_habitat_*.py)")
    if not os.environ.get("FINEVLN_HABITAT_SCENES") or not os.environ.get("FINEVLN_HABITAT_EPISODES"):
        return "habitat-sim is importable but FINEVLN_HABITAT_SCENES / FINEVLN_HABITAT_EPISODES are not set"
    return None


def habitat_case(tmp_path):
    """(env, episode): the first episode of FINEVLN_HABITAT_SPLIT (default val_unseen) of the VLN-CE
    episodes in FINEVLN_HABITAT_EPISODES, in the scenes of FINEVLN_HABITAT_SCENES."""
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env

    episodes = os.environ["FINEVLN_HABITAT_EPISODES"]
    split = os.environ.get("FINEVLN_HABITAT_SPLIT", "val_unseen")
    episode = sorted(open_dataset(episodes, split).episodes, key=lambda e: e.episode_id)[0]
    return make_env(episodes, name="habitat", scenes_dir=os.environ["FINEVLN_HABITAT_SCENES"]), episode


# env name -> (None if it can run here else the reason, case factory tmp_path -> (env, episode))
ENV_CASES = {
    "miniworld": (lambda: None, miniworld_case),
    "habitat": (habitat_available, habitat_case),
}


def has_module(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def learned_world_model_case(env, episode, tmp_path) -> dict:
    """A learned world model quickly fitted (40 Adam steps of a narrow network) to 40 frames of
    random actions in the case's own env, saved and loaded through its safetensors checkpoint:
    ``build_world_model("learned", env, **options)`` options."""
    from finevln.core.actions import NUM_ACTIONS
    from finevln.worldmodels.learned.checkpoint import action_space, save_model
    from finevln.worldmodels.learned.model import NextFrameNet, WorldModelNetConfig
    from finevln.worldmodels.learned.train import Clips, make_batch, unrolled_loss, windows

    rng = np.random.default_rng(0)
    frames, actions = [env.reset(episode).rgb.copy()], []
    for _ in range(40):
        a = int(rng.choice([1, 1, 2, 3]))
        actions.append(a)
        frames.append(env.step(a).rgb.copy())
    actions.append(0)
    rgb = np.stack(frames)
    clips = Clips(rgb, np.asarray(actions, np.int64), np.zeros(len(rgb), np.int64), np.zeros(1, np.int64), ["c0"])
    torch.manual_seed(0)
    net = NextFrameNet(WorldModelNetConfig(image_hw=tuple(rgb.shape[1:3]), channels=(8, 16, 16), action_dim=8))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    rows = windows(clips, 2)
    for step in range(40):
        batch = make_batch(clips, rng.choice(rows, 8), net.cfg.context, 2, NUM_ACTIONS)
        loss = unrolled_loss(net, *batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = tmp_path / "world_model"
    save_model(out, net, {"budget": "contract", "split": "train", "action_space": action_space()})
    return {"checkpoint": str(out)}


# world model name -> build options for build_world_model(name, env, **options): (env, episode, tmp_path) -> dict
WORLD_MODEL_CASES = {
    "simulator": lambda env, episode, tmp_path: {},
    "learned": learned_world_model_case,
}
