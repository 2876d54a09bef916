"""The weights shipped for the embedded default: found by the building code's own cache keys,
copied verified, and the shipped keys are those of the default configs (a config change finds
nothing shipped, so it is never served stale weights)."""

import json
from pathlib import Path

import pytest

from finevln.core import shipped

REPO = Path(__file__).resolve().parents[2]


def _fake_shipped(root: Path, kind: str, key: str) -> Path:
    src = root / "built"
    src.mkdir(parents=True, exist_ok=True)
    (src / "w.safetensors").write_bytes(b"weights")
    (src / "meta.json").write_text("{}")
    return shipped.ship(kind, key, src, ["w.safetensors", "meta.json"], "test", root=root / "weights")


def test_install_copies_verified_files_and_refuses_a_damaged_one(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "SHIPPED_ROOT", tmp_path / "weights")
    folder = _fake_shipped(tmp_path, "vision_tower", "abc")
    assert shipped.shipped_keys("vision_tower") == ["abc"]
    assert not shipped.install_shipped("vision_tower", "other", tmp_path / "dest")  # another key: nothing
    assert shipped.install_shipped("vision_tower", "abc", tmp_path / "dest", log=lambda m: None)
    assert (tmp_path / "dest" / "w.safetensors").read_bytes() == b"weights"
    assert not list((tmp_path / "dest").glob(".*.tmp"))
    monkeypatch.setenv(shipped.NO_SHIPPED_ENV, "1")
    assert shipped.shipped_dir("vision_tower", "abc") is None  # shipping turned off: build
    monkeypatch.delenv(shipped.NO_SHIPPED_ENV)
    (folder / "w.safetensors").write_bytes(b"weightz")
    with pytest.raises(shipped.ShippedWeightsError, match="w.safetensors: SHA-256 differs"):
        shipped.install_shipped("vision_tower", "abc", tmp_path / "dest2")
    assert not (tmp_path / "dest2" / "w.safetensors").exists()


@pytest.fixture(scope="module")
def default_houses(tmp_path_factory):
    """The embedded default's training-house scene files (no episodes rendered: the cache keys
    depend on the houses and the configs only)."""
    from finevln.datasets.scenes import save_scene
    from finevln.envs.miniworld.generate import GenerateConfig, scene_ids
    from finevln.envs.miniworld.houses import generate_house

    root = tmp_path_factory.mktemp("embedded")
    cfg = GenerateConfig()
    train = []
    for sid, (kind, seed) in scene_ids(cfg).items():
        if kind == "train":
            save_scene(root, generate_house(sid, seed, cfg.house))
            train.append(sid)
    return root, sorted(train)


def test_the_shipped_keys_are_those_of_the_default_configs(default_houses):
    from finevln.encoders.vision.pretrain import PretrainConfig
    from finevln.encoders.vision.tower import TOWER_META, VisionTowerConfig
    from finevln.encoders.vision.views import tower_key
    from finevln.qa_pretraining.pretrain import build_vlm, identity, load_tower_with_hash, pretrained_dir
    from finevln.train.config import load_experiment

    root, houses = default_houses
    key = tower_key(root, houses, VisionTowerConfig(), PretrainConfig())
    assert shipped.shipped_keys("vision_tower") == [key], "rebuild with scripts/ship_default_weights.py --write"
    tower_dir = shipped.shipped_dir("vision_tower", key)
    assert json.loads((tower_dir / TOWER_META).read_text())["data_hash"] == key
    tower, tower_hash = load_tower_with_hash(tower_dir)
    cfg = load_experiment(REPO / "experiments" / "base_discrete.yaml", [])
    assert cfg.grounding.pretrain and not cfg.grounding.checkpoint
    ident = identity(cfg.backbone, build_vlm(cfg.backbone, tower), tower_hash)
    vlm_key = pretrained_dir(root, cfg.backbone, cfg.grounding, ident, houses=houses).name
    assert shipped.shipped_keys("pretrained_vlm") == [vlm_key], "rebuild with scripts/ship_default_weights.py --write"
    # a changed config has another key, for which nothing is shipped
    other = load_experiment(REPO / "experiments" / "base_discrete.yaml", ["grounding.steps=7"])
    assert pretrained_dir(root, other.backbone, other.grounding, ident, houses=houses).name != vlm_key
    assert tower_key(root, houses, VisionTowerConfig(), PretrainConfig(epochs=99)) != key


def test_a_shipped_vlm_loads_into_the_default_policy():
    """The shipped pretrained VLM has every weight the default backbone's VLM has (strict load)."""
    from finevln.qa_pretraining.pretrain import build_vlm, identity, load_pretrained, load_tower_with_hash
    from finevln.train.config import load_experiment

    (tkey,), (vkey,) = shipped.shipped_keys("vision_tower"), shipped.shipped_keys("pretrained_vlm")
    tower, tower_hash = load_tower_with_hash(shipped.shipped_dir("vision_tower", tkey))
    cfg = load_experiment(REPO / "experiments" / "base_discrete.yaml", [])
    vlm = build_vlm(cfg.backbone, tower)
    meta = load_pretrained(vlm, shipped.shipped_dir("pretrained_vlm", vkey), identity(cfg.backbone, vlm, tower_hash))
    assert meta["held_out_accuracy"]
