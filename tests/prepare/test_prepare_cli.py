"""``finevln prepare`` end to end on a tiny generated embedded benchmark (real reader, rules
parser, simulator boxes, a random-weight vision tower saved where pretraining puts it, depth
geometry, MiniWorld counterfactuals)."""

import json

import pytest
import torch

from finevln.cli import main


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset
    from finevln.encoders.vision.pretrain import save_tower
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig

    root = tmp_path_factory.mktemp("tiny")
    generate_dataset(root, GenerateConfig.tiny(), progress=False)
    torch.manual_seed(0)
    tower = VisionTower(VisionTowerConfig(image_size=64, grid=8, width=16, depth=1, heads=2, stem_channels=(4, 8)))
    save_tower(tower, root / "vision_tower", {"data_hash": "random-test-tower"})
    return root


def _tree(path):
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.mark.sim
def test_prepare_cli_resumes_checks_and_reads_back(data, tmp_path, capsys):
    from finevln.train.sources.store import PreparedDataset, collate

    out = tmp_path / "store"
    base = ["prepare", "--data", str(data), "--out", str(out), "--split", "train", "--no-progress"]
    assert main(base + ["--max-episodes", "2"]) == 0  # an interrupted run: 2 of 4 episodes
    assert not (out / "train" / "manifest.json").exists()
    assert main(base) == 0  # the rerun finishes the other 2
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["train"]["done_before"] == 2 and summary["train"]["complete"]
    assert main(["prepare", "--check", str(out)]) == 0
    manifest = json.loads((out / "train" / "manifest.json").read_text())
    c = manifest["counts"]
    assert c["episodes_kept"] == 4 and manifest["identities"]["parser"].startswith("rules@")
    assert sum(d["supervised"] for d in c["targets"]["per_slot"]) > 0 and c["counterfactual"]["negatives"] > 0
    assert (out / "parse_cache.jsonl").exists()
    # One uninterrupted run gives the same chunk bytes and the same manifest (but for the
    # parse-cache path in the config, which names the other directory).
    again = tmp_path / "again"
    assert main(["prepare", "--data", str(data), "--out", str(again), "--split", "train", "--no-progress"]) == 0
    assert _tree(again / "train" / "chunks") == _tree(out / "train" / "chunks")
    other = json.loads((again / "train" / "manifest.json").read_text())
    assert other["config_hash"] == manifest["config_hash"]
    assert other["episodes"] == manifest["episodes"] and other["counts"] == manifest["counts"]
    ds = PreparedDataset(out, "train", num_slots=2, history=4, chunk=4)
    batch = collate([ds[i] for i in range(0, len(ds), 7)])
    assert batch.fine is not None and batch.current_features.shape[1:] == (64, 16)


@pytest.mark.sim
def test_prepare_cli_wrong_layout_and_missing_tower(data, tmp_path, capsys):
    assert main(["prepare", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "s")]) == 2
    assert "no split 'train'" in capsys.readouterr().err
    assert main(["prepare", "--data", str(data), "--out", str(tmp_path / "s"), "--split", "val_seen",
                 "--vision-tower", str(tmp_path / "no_tower"), "--no-progress"]) == 2
    assert "pretrain" in capsys.readouterr().err


@pytest.mark.sim
def test_skipped_episode_is_named_once_and_in_the_summary(data, tmp_path, capsys):
    import shutil

    from finevln.datasets import lerobot as lr
    from finevln.datasets.reader import open_dataset

    root = tmp_path / "data"
    shutil.copytree(data, root)
    ds = open_dataset(root, "train")
    victim = ds.episodes[0].episode_id
    traj = ds._trajectories[victim]
    lr.parquet_path(traj.scene_dir, traj.episode_index).write_bytes(b"not a parquet file")
    out = tmp_path / "store"
    assert main(["prepare", "--data", str(root), "--out", str(out), "--split", "train", "--no-progress"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["train"]["skipped_episodes"] == [victim]
    assert f"skipped {victim}" in captured.err
    skip = next((out / "train").rglob("*.skip.json"))
    detail = json.loads(skip.read_text())["detail"]
    assert detail.startswith(f"episode {victim}: ") and detail.count("episode ") == 1, detail


def test_second_unsharded_prepare_is_refused_naming_the_pid(data, tmp_path, capsys):
    import os

    from finevln.core.locks import output_lock

    out = tmp_path / "store"
    with output_lock(out / "train", "finevln prepare train (test holder)"):
        rc = main(["prepare", "--data", str(data), "--out", str(out), "--split", "train", "--no-progress"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2 and len(err) == 1 and f"pid {os.getpid()}" in err[0]
    assert not list((out / "train").rglob("*.npz"))


@pytest.mark.sim
def test_a_corrupted_chunk_is_refused_by_train_and_rebuilt_by_prepare(data, tmp_path, capsys):
    """One flipped byte in a chunk's float16 ``semantic`` tensor: ``finevln train`` refuses the
    store naming the chunk (exit 2) and rerunning ``finevln prepare`` rebuilds it (not re-blessed)."""
    from prep_helpers import flip_tensor_byte

    out = tmp_path / "store"
    assert main(["prepare", "--data", str(data), "--out", str(out), "--split", "train", "--no-progress"]) == 0
    chunk = sorted((out / "train" / "chunks").glob("*.safetensors"))[0]
    clean = chunk.read_bytes()
    config = tmp_path / "run.yaml"
    config.write_text("name: from-store\n")
    train = ["train", str(config), f"output_dir={tmp_path / 'run'}", "data.source=store", f"data.root={data}",
             f"data.store={out}", "data.val_split=", "backbone.vlm.hidden_size=32", "backbone.vlm.num_layers=1",
             "backbone.vlm.history_frames=2", "backbone.vlm.history_tokens=1", "fine.num_slots=2", "fine.sgad_width=32",
             "fine.sgad_depth=1", "fine.contrastive_dim=16", "train.steps=1", "train.batch_size=2",
             "train.progress=false"]
    assert main(train + ["--no-resume"]) == 0
    flip_tensor_byte(chunk)
    assert main(["prepare", "--check", str(out)]) == 1
    capsys.readouterr()
    assert main(train + ["--no-resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == err.splitlines()[-1] and f"{chunk}: SHA-256 differs from manifest.json; rerun finevln prepare" in err
    assert main(["prepare", "--data", str(data), "--out", str(out), "--split", "train", "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(summary["train"]["rebuilt"]) == 1 and summary["train"]["prepared"] == 1
    assert main(["prepare", "--check", str(out)]) == 0 and chunk.read_bytes() == clean
