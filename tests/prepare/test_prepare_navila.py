"""``finevln prepare --processor navila``: a store for the NaVILA backbone, made with a tiny random
NaVILA checkpoint in VILA's layout (its tokenizer and its own frozen SigLIP layers), on toy
demonstrations in the InternData-N1 layout (no renderer); the NaVILA backbone trains on it with
FINE, and a store of another f_enc is refused at train start."""

import csv

import numpy as np
import pytest

from finevln.backbones.navila.processor import NavilaProcessor
from finevln.cli import main
from finevln.core.config import ConfigError
from finevln.prepare.store import SplitStore, read_chunk
from finevln.train.config import load_experiment
from finevln.train.loop import train

from contract_cases import tiny_navila_dir
from prep_helpers import toy_episodes, write_toy_interndata
from train_helpers import TINY

NAVILA = ["--processor", "navila", "--world-model", "none", "--no-progress", "--set", "targets.grid_hw=[4,4]",
          "--set", "navila.tuned_vision_layers=1"]


def prepare(data, out, *extra):
    return main(["prepare", "--data", str(data), "--out", str(out), "--split", "train", *extra])


@pytest.fixture(scope="module")
def navila_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("navila_prep")
    data = write_toy_interndata(root / "data", episodes=toy_episodes(2)[:2])
    assert prepare(data, root / "store", *NAVILA, "--model-dir", tiny_navila_dir()) == 0
    return data, root / "store"


def run_config(tmp_path, data, store, *extra):
    return load_experiment(TINY, [f"output_dir={tmp_path / 'run'}", "backbone.name=navila",
                                  f"backbone.navila.model_dir={tiny_navila_dir()}", "backbone.navila.tuned_vision_layers=1",
                                  "backbone.vlm.max_instruction_tokens=32", "data.source=store", f"data.root={data}",
                                  f"data.store={store}", "data.budget=", "data.val_split=", "train.batch_size=4", *extra])


def test_the_store_holds_the_checkpoints_own_f_enc_and_token_ids(navila_store):
    from finevln.datasets.reader import open_dataset

    data, store = navila_store
    manifest = SplitStore(store, "train").manifest()
    proc = NavilaProcessor(tiny_navila_dir(), 128, tuned_vision_layers=1)
    assert manifest["config"]["processor"] == "navila"
    assert manifest["dims"]["semantic_dim"] == proc.feature_dim == 16 and manifest["dims"]["grid_hw"] == [4, 4]
    assert manifest["identities"]["tokenizer"] == proc.tokenizer_identity
    assert manifest["identities"]["semantic_teacher"] == proc.vision_identity
    assert manifest["identities"]["semantic_teacher"].endswith(":56px:0layers")  # 1 selected layer less 1 tuned
    source = open_dataset(data, "train")
    episode = source.episodes[0]
    arrays, _ = read_chunk(store / "train" / manifest["episodes"][0]["chunk"])
    assert arrays["instruction_ids"].tolist() == proc.instruction_ids(episode.instruction)
    want = proc.frame_features(source.demonstration(episode.episode_id).rgb).numpy()
    np.testing.assert_allclose(arrays["semantic"].astype(np.float32), want, rtol=2e-3, atol=2e-3)  # float16 store


def test_navila_trains_on_it_with_fine_and_refuses_another_f_enc(navila_store, tmp_path):
    data, store = navila_store
    train(run_config(tmp_path, data, store, "fine.method=fine", "train.steps=2"), resume=False)
    log = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert len(log) == 2 and all(np.isfinite(float(r["loss"])) for r in log)
    assert float(log[0]["L_exp"]) > 0  # FINE's explicit loss on the SigLIP f_enc targets
    with pytest.raises(ConfigError, match=r"f_enc is navila-vision@\w+:56px:0layers.*gives navila-vision@\w+:56px:1layers"):
        train(run_config(tmp_path / "other", data, store, "backbone.navila.tuned_vision_layers=0"), resume=False)


def test_prepare_names_what_is_missing(navila_store, tmp_path, capsys):
    data, _ = navila_store
    assert prepare(data, tmp_path / "store", *NAVILA) == 2  # no checkpoint folder
    assert "prepare.processor: navila needs prepare.navila.model_dir" in capsys.readouterr().err
