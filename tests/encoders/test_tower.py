import json
import numpy as np
import pytest
import torch

from finevln.core.config import ConfigError, from_dict
from finevln.encoders.vision.pretrain import PretrainConfig, cached_tower, data_hash, patch_targets, pretrain_tower, save_tower
from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig, load_vision_tower

TINY = VisionTowerConfig(image_size=32, grid=4, width=32, depth=1, heads=4, stem_channels=(8, 16), num_classes=4)
COLOURS = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200], [200, 200, 40]], np.uint8)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def toy_views(n, seed):
    """Procedural labelled frames: each 8x8 block is one class, drawn in its colour with noise;
    depth grows with the class id (a stand-in scene with pixel-exact labels)."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 4, (n, 4, 4))
    semantic = blocks.repeat(8, 1).repeat(8, 2)
    rgb = COLOURS[semantic].astype(np.int16) + rng.integers(-30, 30, (n, 32, 32, 3))
    depth = (1.0 + semantic).astype(np.float32) * rng.uniform(0.9, 1.1, (n, 1, 1)).astype(np.float32)
    return {"rgb": rgb.clip(0, 255).astype(np.uint8), "depth": depth, "semantic": semantic}


def test_tower_shapes_and_input_checks():
    tower = VisionTower(VisionTowerConfig())
    rgb = np.zeros((2, 96, 96, 3), np.uint8)
    assert tower.encode(rgb).shape == (2, 64, 128)
    assert tower.encode(np.zeros((1, 120, 160, 3), np.uint8)).shape == (1, 64, 128)  # resized
    with pytest.raises(ValueError, match="uint8"):
        tower.encode(rgb.astype(np.float32))
    with pytest.raises(ConfigError, match="vision.image_size: 90 must be a multiple of 4"):
        from_dict(VisionTowerConfig, {"image_size": 90, "grid": 8}, "vision")


def test_patch_targets_majority_class_and_log_mean_depth():
    sem = np.zeros((1, 4, 4), np.int64)
    sem[0, :2, :2] = [[1, 1], [1, 2]]  # top-left patch: 3 x class 1, 1 x class 2
    sem[0, 2:, 2:] = 3
    depth = np.ones((1, 4, 4), np.float32)
    depth[0, :2, 2:] = [[1.0, 3.0], [2.0, 2.0]]
    classes, log_depth = patch_targets(sem, depth, grid=2, num_classes=4)
    assert classes.tolist() == [[1, 0, 0, 3]]
    assert torch.allclose(log_depth, torch.tensor([[0.0, float(np.log(2.0)), 0.0, 0.0]]))
    with pytest.raises(ValueError, match="semantic ids"):
        patch_targets(sem + 4, depth, 2, 4)


def test_pretraining_learns_labels_and_caches(tmp_path):
    train, val = toy_views(256, 0), toy_views(64, 1)
    cfg = PretrainConfig(num_views=256, val_views=64, epochs=6, batch_size=32, lr=3e-3, warmup_steps=5)
    tower, metrics = pretrain_tower(train, val, TINY, cfg)
    held = metrics["heldout"]
    assert held["semantic_accuracy"] > 0.9 > held["majority_class_accuracy"] + 0.3
    assert held["depth_abs_rel"] < 0.25
    assert not any(p.requires_grad for p in tower.parameters())
    key = data_hash(["scene_a:0"], TINY, cfg)
    save_tower(tower, tmp_path, {"data_hash": key, "metrics": metrics})
    loaded = load_vision_tower(tmp_path)
    assert torch.equal(loaded.encode(val["rgb"][:4]), tower.encode(val["rgb"][:4]))
    assert loaded.identity.startswith(f"vision-tower@{key}")
    assert cached_tower(tmp_path, key) is not None
    assert cached_tower(tmp_path, data_hash(["scene_b:0"], TINY, cfg)) is None  # other houses: rebuild
    with pytest.raises(FileNotFoundError, match="pretrain-vision"):
        load_vision_tower(tmp_path / "missing")


def test_pretrain_vision_cli_names_a_missing_data_directory(tmp_path, capsys):
    from finevln.cli import main

    assert main(["pretrain-vision", "--data", str(tmp_path / "nowhere")]) == 2  # an expected error
    assert "nowhere" in capsys.readouterr().err


def flip_last_byte(path):
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # inside the last tensor's data: still a loadable safetensors file
    path.write_bytes(bytes(data))


def test_a_tampered_tower_is_refused_and_not_reused_from_the_cache(tmp_path):
    from finevln.encoders.vision.tower import TOWER_META, TOWER_WEIGHTS

    key = "k"
    save_tower(VisionTower(TINY), tmp_path, {"data_hash": key})
    assert cached_tower(tmp_path, key) is not None
    flip_last_byte(tmp_path / TOWER_WEIGHTS)
    with pytest.raises(ValueError, match=r"tower.safetensors: SHA-256 differs from tower.json; rebuild"):
        load_vision_tower(tmp_path)
    said = []
    assert cached_tower(tmp_path, key, said.append) is None and "rebuilding" in said[0]  # ensure_vision_tower rebuilds
    meta = json.loads((tmp_path / TOWER_META).read_text())
    del meta["weights_sha256"]
    (tmp_path / TOWER_META).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="no SHA-256 recorded in tower.json"):
        load_vision_tower(tmp_path)
