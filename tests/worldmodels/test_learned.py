"""The learned world model: trained by ``finevln train-world-model`` on one budget's training
demonstrations only, resumable to the same weights, refused for another resolution or action
space, its non-finite rollouts counted and never written, and its counterfactuals re-detected
on the generated frames by the vision tower's semantic classes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from finevln.core.actions import Action
from finevln.core.config import ConfigError, config_hash, from_dict

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """One 2-room house, 3 training episodes at 64 x 64 (lossless frames)."""
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset
    from finevln.envs.miniworld.houses import HouseConfig
    from finevln.envs.miniworld.routes import RouteConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("wm_data")
    generate_dataset(root, GenerateConfig(
        seed=5, train_houses=1, train_episodes_per_house=3, val_seen_episodes=0, val_unseen_houses=0,
        val_unseen_episodes_per_house=0, width=64, height=64, workers=0, rgb_format="png",
        house=HouseConfig(min_rooms=2, max_rooms=2, min_landmarks=4, max_landmarks=4),
        route=RouteConfig(max_landmarks=1, max_length=5.0, min_length=2.0, other_room_prob=0.0)), progress=False)
    return root


def _cfg(**kw):
    from finevln.core.config import from_dict
    from finevln.worldmodels.learned.train import PRESETS, WorldModelTrainConfig

    base = json.loads(json.dumps(PRESETS["tiny"]))
    base["net"]["image_hw"] = [64, 64]
    base.update(kw)
    return from_dict(WorldModelTrainConfig, base, "world_model")


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    """The CLI run on D30 (the smallest budget)."""
    from finevln.cli import main

    out = tmp_path_factory.mktemp("wm") / "d30"
    assert main(["train-world-model", "--data", str(data), "--budget", "D30", "--preset", "tiny", "--out", str(out),
                 "--no-progress"]) == 0
    return out


def test_trained_on_its_budget_only_in_safetensors(data, trained):
    from safetensors.torch import load_file

    from finevln.datasets.budgets import load_budget

    meta = json.loads((trained / "world_model.json").read_text())
    d30, d100 = load_budget(data, "D30"), load_budget(data, "D100")
    assert len(d30) < len(d100)
    assert meta["budget"] == "D30" and meta["split"] == "train" and meta["episodes"] == len(d30)
    assert meta["episode_hash"] == config_hash(sorted(d30)) and meta["finished"]
    assert meta["image_hw"] == [64, 64] and meta["action_space"]["num_actions"] == 4
    weights = load_file(str(trained / "world_model.safetensors"))
    assert weights and all(torch.isfinite(v).all() for v in weights.values())
    assert (trained / "train_state.safetensors").is_file()


def test_resume_after_a_kill_gives_the_same_weights(data, tmp_path):
    from safetensors.torch import load_file

    from finevln.worldmodels.learned.train import train_world_model

    cfg = _cfg(budget="D100", epochs=2, save_every=2, max_episodes=1)
    whole = train_world_model(data, tmp_path / "whole", cfg)
    part = train_world_model(data, tmp_path / "part", cfg, stop_after_steps=3)  # killed after 3 steps
    assert not part.meta["finished"] and part.meta["steps"] == 3
    resumed = train_world_model(data, tmp_path / "part", cfg)
    assert resumed.resumed_from_step == 3 and resumed.meta["finished"]
    a, b = load_file(str(tmp_path / "whole/world_model.safetensors")), load_file(str(tmp_path / "part/world_model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert whole.meta["weights_sha256"] == resumed.meta["weights_sha256"]
    again = train_world_model(data, tmp_path / "whole", cfg)  # finished: found, not retrained
    assert again.meta["weights_sha256"] == whole.meta["weights_sha256"] and not again.epoch_seconds


def _context(data, t=3):
    from finevln.datasets.reader import open_dataset
    from finevln.worldmodels import RolloutContext

    source = open_dataset(data, "train")
    demo = source.demonstration(source.episodes[0].episode_id)
    return demo, RolloutContext(demo.episode, t, demo.actions[:t], context_frames=np.asarray(demo.rgb)[: t + 1])


def test_other_resolution_or_action_space_is_refused_naming_the_fields(data, trained, tmp_path):
    import shutil

    from finevln.worldmodels import build_world_model
    from finevln.worldmodels.learned.checkpoint import load_model

    with pytest.raises(ValueError, match=r"image_hw: checkpoint \[64, 64\], needed \[96, 96\]"):
        load_model(trained, image_hw=(96, 96))
    other = tmp_path / "other"
    shutil.copytree(trained, other)
    meta = json.loads((other / "world_model.json").read_text())
    meta["action_space"]["num_actions"], meta["action_space"]["turn_step_deg"] = 6, 30.0
    (other / "world_model.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"action_space.num_actions: checkpoint 6, needed 4.*action_space.turn_step_deg"):
        build_world_model("learned", checkpoint=other)
    wm = build_world_model("learned", checkpoint=trained)
    demo, ctx = _context(data)
    ctx.context_frames = np.zeros((2, 96, 96, 3), np.uint8)
    with pytest.raises(ValueError, match=r"image_hw: checkpoint \[64, 64\], needed \[96, 96\]"):
        wm.rollout(ctx, np.ones(4, np.int64))
    from finevln.prepare.pipeline import PrepareConfig, check_world_model_resolution

    with pytest.raises(ConfigError, match="prepare.world_model: learned needs prepare.world_model_path"):
        from_dict(PrepareConfig, {"world_model": "learned"}, "prepare")
    check_world_model_resolution(wm, data)  # the data's own resolution: accepted
    info = json.loads((data / "dataset.json").read_text())
    fake = tmp_path / "data96"
    fake.mkdir()
    (fake / "dataset.json").write_text(json.dumps(dict(info, resolution=[96, 96])))
    with pytest.raises(ValueError, match="image_hw"):
        check_world_model_resolution(wm, fake)


def test_rollout_steps_determinism_and_action_dependence(data, trained):
    from finevln.worldmodels import build_world_model

    wm = build_world_model("learned", checkpoint=trained)
    assert wm.identity.startswith("learned-wm@D30:")
    demo, ctx = _context(data)
    seq = np.asarray([1, 1, 2, 1, 3], np.int64)
    roll = wm.rollout(ctx, seq, keep_from=3)
    assert roll.steps.tolist() == [7, 8] and roll.rgb.shape == (2, 64, 64, 3) and roll.rgb.dtype == np.uint8
    assert roll.boxes is None  # no simulator: landmarks are re-detected on the frames
    assert np.array_equal(wm.rollout(ctx, seq, keep_from=3).rgb, roll.rgb)
    left = wm.rollout(ctx, np.asarray([2] * 3), keep_from=2).rgb[0]
    right = wm.rollout(ctx, np.asarray([3] * 3), keep_from=2).rgb[0]
    assert not np.array_equal(left, right)  # the action conditions the generated frame


def _tower(box_class: int | None = None):
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig

    torch.manual_seed(0)
    tower = VisionTower(VisionTowerConfig(grid=4, width=32, depth=1, heads=2, stem_channels=(8, 16)))
    if box_class is not None:  # every patch's most likely class is box_class
        with torch.no_grad():
            tower.semantic_head.weight.zero_()
            tower.semantic_head.bias.fill_(-5.0)
            tower.semantic_head.bias[box_class] = 5.0
    return tower.eval().requires_grad_(False)


def test_tower_semantic_detector_finds_the_phrase_category():
    from finevln.envs.miniworld.views import SEMANTIC_CLASSES
    from finevln.prepare.detection import DetectionFrame, TowerSemanticDetector, category_of_phrase

    assert category_of_phrase("the red box", SEMANTIC_CLASSES) == SEMANTIC_CLASSES.index("box")
    assert category_of_phrase("office chair", SEMANTIC_CLASSES) == SEMANTIC_CLASSES.index("office_chair")
    assert category_of_phrase("rubber ducks", SEMANTIC_CLASSES) == SEMANTIC_CLASSES.index("duckie")
    assert category_of_phrase("sofa", SEMANTIC_CLASSES) is None
    det = TowerSemanticDetector(_tower(SEMANTIC_CLASSES.index("box")), SEMANTIC_CLASSES)
    frame = DetectionFrame.from_image(np.full((64, 64, 3), 90, np.uint8))
    box, plant, sofa = det.detect(frame, ["blue box", "plant", "sofa"])
    assert box is not None and box.as_array().tolist() == [0.0, 0.0, 64.0, 64.0] and box.score > 0.9
    assert plant is None and sofa is None


def test_learned_counterfactuals_are_redetected_and_non_finite_ones_counted(data, trained):
    from finevln.envs.miniworld.views import SEMANTIC_CLASSES
    from finevln.prepare.counterfactuals import CounterfactualConfig, episode_counterfactual_frames
    from finevln.prepare.detection import TowerSemanticDetector
    from finevln.prepare.pipeline import detector_redetect
    from finevln.prepare.targets import box_patches
    from finevln.worldmodels import build_world_model

    demo, _ = _context(data)
    n = demo.num_frames
    rgb = np.asarray(demo.rgb)
    patches = lambda b: box_patches(b, (64, 64), (4, 4), 0.3)  # noqa: E731
    args = (demo.actions, rgb, demo.episode, np.zeros(n, np.int32), np.arange(n, dtype=np.int32), ["red box"], [None])
    cfg = CounterfactualConfig()
    wm = build_world_model("learned", checkpoint=trained)
    found = episode_counterfactual_frames(*args, wm, detector_redetect(
        TowerSemanticDetector(_tower(SEMANTIC_CLASSES.index("box")), SEMANTIC_CLASSES), demo), patches, cfg)
    c = found.counts
    assert c["rollouts"] > 0 and c["negatives"] == c["rollouts"] and c["non_finite_rollout"] == 0
    ok = found.slot_index[:, 0] >= 0
    t = np.nonzero(ok)[0]
    # t~ = t + n, n = min(H, T - t): the one post-divergence frame (the rollout ends at T near the end)
    assert np.array_equal(found.frame_step[ok, 0], np.minimum(t + 10, n - 1))
    assert found.frames.shape == (c["negatives"], 64, 64, 3) and found.patch_mask[0].all()
    missing = episode_counterfactual_frames(*args, wm, detector_redetect(
        TowerSemanticDetector(_tower(SEMANTIC_CLASSES.index("plant")), SEMANTIC_CLASSES), demo), patches, cfg)
    assert missing.counts["not_detected"] == missing.counts["rollouts"] > 0 and len(missing.frames) == 0
    with torch.no_grad():
        wm.net.head.bias.fill_(float("nan"))  # a diverged model
    broken = episode_counterfactual_frames(*args, wm, detector_redetect(
        TowerSemanticDetector(_tower(SEMANTIC_CLASSES.index("box")), SEMANTIC_CLASSES), demo), patches, cfg)
    assert broken.counts["non_finite_rollout"] == c["rollouts"] and broken.counts["rollouts"] == 0
    assert len(broken.frames) == 0 and (broken.slot_index < 0).all()


def test_tampered_weights_or_training_state_are_refused(data, trained, tmp_path):
    import shutil

    from finevln.worldmodels.learned.checkpoint import load_model
    from finevln.worldmodels.learned.train import train_world_model

    def flip(path):
        raw = bytearray(path.read_bytes())
        raw[-1] ^= 0x01  # inside the last tensor: still a loadable safetensors file
        path.write_bytes(bytes(raw))

    copy = tmp_path / "d30"
    shutil.copytree(trained, copy)
    load_model(copy)
    flip(copy / "world_model.safetensors")
    with pytest.raises(ValueError, match="world_model.safetensors: SHA-256 differs from world_model.json"):
        load_model(copy)
    with pytest.raises(ValueError, match="world_model.safetensors: SHA-256 differs"):  # finished: not reused
        train_world_model(data, copy, _cfg(budget="D30"))
    cfg = _cfg(budget="D100", epochs=2, save_every=2, max_episodes=1)
    train_world_model(data, tmp_path / "part", cfg, stop_after_steps=3)
    flip(tmp_path / "part" / "train_state.safetensors")
    with pytest.raises(ValueError, match="train_state.safetensors: SHA-256 differs from train_state.json"):
        train_world_model(data, tmp_path / "part", cfg)
