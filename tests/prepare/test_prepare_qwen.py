"""``finevln prepare --processor qwen2_5_vl``: a store for the Qwen2.5-VL backbones, made with a tiny
random-weight Qwen2.5-VL directory built offline (its tokenizer and its own frozen vision encoder),
on toy demonstrations written in the InternData-N1 layout (no renderer); a Qwen backbone trains on
it with FINE, and a store of another processor is refused at train start."""

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest

from finevln.backbones.qwen2_5_vl.config import QwenPrepareConfig
from finevln.backbones.qwen2_5_vl.processor import QwenVLProcessor
from finevln.cli import main
from finevln.core.config import ConfigError, from_dict
from finevln.prepare.parsing import ParserConfig
from finevln.prepare.pipeline import PrepareConfig, build_components, prepare_split
from finevln.prepare.store import SplitStore, read_chunk
from finevln.prepare.targets import TargetConfig
from finevln.train.config import load_experiment
from finevln.train.loop import train
from finevln.worldmodels import SimulatorWorldModel

from contract_cases import tiny_qwen_dir
from prep_helpers import ToyEnv, ToySource, toy_episodes, write_toy_interndata
from train_helpers import TINY

# 56 px -> a 4 x 4 patch grid of the tiny model's 16-wide f_enc (2 x 2 merged tokens per frame)
QWEN = ["--processor", "qwen2_5_vl", "--world-model", "none", "--no-progress", "--set", "qwen.image_size=56"]


def prepare(data, out, *extra):
    return main(["prepare", "--data", str(data), "--out", str(out), "--split", "train", *extra])


@pytest.fixture(scope="module")
def qwen_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("qwen_prep")
    data = write_toy_interndata(root / "data", episodes=toy_episodes(2)[:2])
    assert prepare(data, root / "store", *QWEN, "--model-dir", tiny_qwen_dir(), "--set", "targets.grid_hw=[4,4]") == 0
    return data, root / "store"


def run_config(tmp_path, data, store, name, *extra):
    return load_experiment(TINY, [f"output_dir={tmp_path / 'run'}", f"backbone.name={name}",
                                  f"backbone.qwen.model_dir={tiny_qwen_dir()}", "backbone.qwen.image_size=56",
                                  "backbone.vlm.max_instruction_tokens=32", "data.source=store", f"data.root={data}",
                                  f"data.store={store}", "data.budget=", "data.val_split=", "train.batch_size=4", *extra])


def test_the_store_holds_the_models_own_f_enc_and_token_ids(qwen_store):
    from finevln.datasets.reader import open_dataset

    data, store = qwen_store
    manifest = SplitStore(store, "train").manifest()
    proc = QwenVLProcessor(tiny_qwen_dir(), 128, image_size=56)
    assert manifest["config"]["processor"] == "qwen2_5_vl"
    assert proc.feature_dim == json.loads(open(f"{tiny_qwen_dir()}/config.json").read())["vision_config"]["hidden_size"]
    assert manifest["dims"]["semantic_dim"] == proc.feature_dim == 16 and manifest["dims"]["grid_hw"] == [4, 4]
    assert tuple(manifest["dims"]["grid_hw"]) == proc.grid_hw
    assert manifest["identities"]["tokenizer"] == proc.tokenizer_identity
    assert manifest["identities"]["semantic_teacher"] == proc.vision_identity
    assert manifest["identities"]["semantic_teacher"].endswith(":56px")
    assert sum(d["supervised"] for d in manifest["counts"]["targets"]["per_slot"]) > 0  # FINE has targets
    source = open_dataset(data, "train")
    episode = source.episodes[0]
    arrays, _ = read_chunk(store / "train" / manifest["episodes"][0]["chunk"])
    assert arrays["instruction_ids"].tolist() == proc.instruction_ids(episode.instruction)
    want = proc.frame_features(source.demonstration(episode.episode_id).rgb).numpy()
    assert arrays["semantic"].shape == want.shape == (19, 16, 16)
    np.testing.assert_allclose(arrays["semantic"].astype(np.float32), want, rtol=2e-3, atol=2e-3)  # float16 store
    assert main(["prepare", "--check", str(store)]) == 0


def test_counterfactual_negatives_are_pooled_from_the_same_f_enc(tmp_path):
    """build_components with the Qwen processor, the toy simulator as world model: the positive y
    and the negatives are pooled Qwen f_enc (16 wide), once per frame."""
    config = PrepareConfig(targets=TargetConfig(max_slots=2, grid_hw=(4, 4)), parser=ParserConfig(name="gt"),
                           world_model="none", processor="qwen2_5_vl",
                           qwen=QwenPrepareConfig(model_dir=tiny_qwen_dir(), image_size=56))
    comps = dataclasses.replace(build_components(config, tmp_path), world_model=SimulatorWorldModel(ToyEnv()))
    report = prepare_split(ToySource(toy_episodes(1)[:1]), tmp_path / "store", "train", config, comps, progress=False)
    assert report.manifest["counts"]["counterfactual"]["negatives"] > 0
    arrays, _ = read_chunk(tmp_path / "store" / "train" / report.manifest["episodes"][0]["chunk"])
    assert arrays["positive"].shape == (19, 16)
    assert arrays["counterfactual"].shape[0] == 19 and arrays["counterfactual"].shape[2] == 16
    assert np.abs(arrays["counterfactual"][arrays["counterfactual_valid"]]).sum() > 0


def test_a_qwen_backbone_trains_on_it_with_fine(qwen_store, tmp_path):
    data, store = qwen_store
    train(run_config(tmp_path, data, store, "qwen2_5_vl_dualvln", "fine.method=fine", "train.steps=2"), resume=False)
    log = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert len(log) == 2 and all(np.isfinite(float(r["loss"])) for r in log)
    assert float(log[0]["L_exp"]) > 0  # FINE's explicit loss on the Qwen f_enc targets


def test_a_store_of_another_processor_is_refused_at_train_start(qwen_store, tmp_path):
    import torch

    from finevln.encoders.vision.pretrain import save_tower
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig

    data, store = qwen_store
    # the embedded processor's store of the same demonstrations (a 16-wide tower: the widths agree,
    # so only the processor check can tell the stores apart)
    torch.manual_seed(0)
    tower = VisionTower(VisionTowerConfig(image_size=32, grid=8, width=16, depth=1, heads=2, stem_channels=(4, 8)))
    save_tower(tower, tmp_path / "tower", {"data_hash": "random-test-tower"})
    embedded = tmp_path / "embedded_store"
    assert prepare(data, embedded, "--world-model", "none", "--no-progress", "--vision-tower", str(tmp_path / "tower")) == 0
    with pytest.raises(ConfigError, match=r"prepared with processor 'embedded'.*backbone.name=qwen2_5_vl_text reads "
                                          r"processor 'qwen2_5_vl'"):
        train(run_config(tmp_path, data, embedded, "qwen2_5_vl_text"), resume=False)
    with pytest.raises(ConfigError, match=r"prepared with processor 'qwen2_5_vl'.*backbone.name=discrete reads "
                                          r"processor 'embedded'"):
        train(run_config(tmp_path, data, store, "discrete"), resume=False)
    with pytest.raises(ConfigError, match=r"f_enc is qwen2_5_vl-vision@\w+:56px.*gives qwen2_5_vl-vision@\w+:112px"):
        train(run_config(tmp_path, data, store, "qwen2_5_vl_text", "backbone.qwen.image_size=112"), resume=False)
    with pytest.raises(ConfigError, match="data.targets=cached"):
        train(run_config(tmp_path, data, store, "qwen2_5_vl_text", "fine.method=fine", "data.targets=online"),
              resume=False)


def test_prepare_names_what_is_missing(qwen_store, tmp_path, capsys):
    data, _ = qwen_store
    out = tmp_path / "store"
    assert prepare(data, out, *QWEN) == 2  # no model directory
    assert "prepare.processor: qwen2_5_vl needs prepare.qwen.model_dir" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(tiny_qwen_dir(), broken)
    (broken / "tokenizer.json").unlink()
    assert prepare(data, out, *QWEN, "--model-dir", str(broken)) == 2
    assert "missing tokenizer.json" in capsys.readouterr().err
    assert prepare(data, out, *QWEN, "--model-dir", tiny_qwen_dir()) == 2  # targets.grid_hw left at (8, 8)
    err = capsys.readouterr().err
    assert "has a (4, 4) patch grid" in err and "set targets.grid_hw=[4, 4]" in err
    assert not (out / "train").exists()  # refused before anything was written
    with pytest.raises(ConfigError, match="prepare.qwen.device: 'gpu': use cpu, cuda or cuda:N"):
        from_dict(QwenPrepareConfig, {"device": "gpu"}, "prepare.qwen")
