import json
import shutil

import numpy as np
import pytest

from finevln.prepare.parsing import ParserConfig
from finevln.prepare.pipeline import PrepareConfig, prepare_split
from finevln.prepare.store import CHUNK_ARRAYS, SplitStore, StoreError, check_store, chunk_stem, encode_chunk, read_chunk
from finevln.prepare.targets import TargetConfig

from prep_helpers import ToySource, flip_tensor_byte, toy_components, toy_episodes

CFG = PrepareConfig(targets=TargetConfig(max_slots=2), parser=ParserConfig(name="gt"))


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    out = tmp_path_factory.mktemp("store")
    prepare_split(ToySource(toy_episodes(2)), out, "train", CFG, toy_components(), data_root="toy", progress=False)
    return out


@pytest.fixture
def copy(store, tmp_path):
    shutil.copytree(store, tmp_path / "s")
    return tmp_path / "s"


def test_check_passes_on_a_fresh_store(store):
    assert check_store(store) == {"train": []}
    assert check_store(store / "train") == {"train": []}  # the split directory itself
    m = SplitStore(store, "train").manifest()
    assert m["counts"]["store_bytes"] == sum(e["bytes"] for e in m["episodes"])
    assert m["code_version"].startswith("0.") and len(m["config_hash"]) == 16


def test_check_catches_a_flipped_byte(copy):
    chunk = copy / "train" / "chunks" / "ep1.safetensors"
    data = bytearray(chunk.read_bytes())
    data[-10] ^= 0xFF  # inside the array data: still a valid safetensors file
    chunk.write_bytes(bytes(data))
    problems = check_store(copy)["train"]
    assert len(problems) == 1 and "ep1.safetensors" in problems[0] and "SHA-256" in problems[0]


def test_check_catches_truncation_deletion_and_bad_counts(copy):
    chunks = copy / "train" / "chunks"
    (chunks / "ep0.safetensors").write_bytes((chunks / "ep0.safetensors").read_bytes()[:100])
    (chunks / "many.safetensors").unlink()
    manifest = copy / "train" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["counts"]["frames"] += 1
    manifest.write_text(json.dumps(m))
    problems = "\n".join(check_store(copy)["train"])
    assert "ep0.safetensors: size" in problems
    assert "many.safetensors: chunk listed in the manifest is missing" in problems
    assert "counts.frames" in problems


def test_unfinished_or_missing_store_says_what_to_do(tmp_path):
    prepare_split(ToySource(toy_episodes(1)), tmp_path, "train", CFG, toy_components(world_model=False),
                  progress=False, max_episodes=1)
    with pytest.raises(StoreError, match="rerun finevln prepare"):
        SplitStore(tmp_path, "train").manifest()
    assert "rerun finevln prepare" in check_store(tmp_path)["train"][0]
    with pytest.raises(StoreError, match="run finevln prepare first"):
        SplitStore(tmp_path, "val_unseen").manifest()
    assert "no prepared split" in check_store(tmp_path / "nothing")[str(tmp_path / "nothing")][0]


def test_chunk_encoding_is_deterministic_and_checked(tmp_path):
    shapes = {"T1": 3, "S": 2, "Np": 4, "Ds": 5, "Dg": 2, "Dt": 3, "K": 2, "Li": 4}
    arrays = {name: np.zeros(tuple(int(s) if s.isdigit() else shapes[s] for s in spec), dtype)
              for name, (dtype, spec) in CHUNK_ARRAYS.items()}
    meta = {"b": 1, "a": [1, 2], "num_frames": 3}
    assert encode_chunk(arrays, meta) == encode_chunk(dict(reversed(list(arrays.items()))), dict(reversed(meta.items())))
    path = tmp_path / "c.safetensors"
    path.write_bytes(encode_chunk(arrays, meta))
    back, meta_back = read_chunk(path)
    assert meta_back == meta and back["future_patch_mask"].dtype == bool
    with pytest.raises(ValueError, match="missing arrays: semantic"):
        encode_chunk({k: v for k, v in arrays.items() if k != "semantic"}, meta)
    path.write_bytes(b"not a chunk")
    with pytest.raises(StoreError, match="c.safetensors: not a readable chunk"):
        read_chunk(path)


def test_chunk_stem_is_a_safe_file_name():
    assert chunk_stem("ep_0001") == "ep_0001"
    odd = chunk_stem("mp3d/17DRP5sb8fy/ep 1")
    assert "/" not in odd and " " not in odd and odd != chunk_stem("mp3d/17DRP5sb8fy/ep_1")
    assert not chunk_stem("..").startswith(".")


def test_cli_check_exit_codes(copy, capsys):
    from finevln.cli import main

    assert main(["prepare", "--check", str(copy)]) == 0
    assert "train: ok" in capsys.readouterr().out
    chunk = copy / "train" / "chunks" / "ep0.safetensors"
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 1
    chunk.write_bytes(bytes(data))
    assert main(["prepare", "--check", str(copy)]) == 1
    assert "ep0.safetensors: SHA-256" in capsys.readouterr().err


def test_training_refuses_a_corrupted_chunk_naming_it(copy):
    from finevln.train.sources.store import PreparedDataset

    assert len(PreparedDataset(copy, "train", num_slots=2)) > 0
    flip_tensor_byte(copy / "train" / "chunks" / "ep1.safetensors")
    with pytest.raises(StoreError) as err:
        PreparedDataset(copy, "train", num_slots=2)
    message = str(err.value)
    assert message.startswith(str(copy / "train" / "chunks" / "ep1.safetensors") + ": SHA-256 differs from manifest.json")
    assert "rerun finevln prepare" in message and "\n" not in message
    # a subset without the corrupted episode trains; opening the chunk later is checked too
    ok = PreparedDataset(copy, "train", num_slots=2, episode_ids=["ep0"])
    ok.entries.append(next(e for e in ok.manifest["episodes"] if e["episode_id"] == "ep1"))
    with pytest.raises(StoreError, match="ep1.safetensors: SHA-256 differs"):
        ok._handle(1)


def test_rerunning_prepare_rebuilds_a_corrupted_chunk_instead_of_listing_it(store, copy, capsys):
    chunk = copy / "train" / "chunks" / "ep1.safetensors"
    flip_tensor_byte(chunk)
    report = prepare_split(ToySource(toy_episodes(2)), copy, "train", CFG, toy_components(), data_root="toy",
                           progress=False)
    assert list(report.rebuilt) == ["ep1"] and report.prepared == 1 and "SHA-256 differs" in report.rebuilt["ep1"]
    assert "rebuilding" in capsys.readouterr().err
    assert check_store(copy) == {"train": []}
    assert chunk.read_bytes() == (store / "train" / "chunks" / "ep1.safetensors").read_bytes()
    assert SplitStore(copy, "train").manifest() == SplitStore(store, "train").manifest()


def test_prepare_rebuilds_a_chunk_without_a_write_record(copy):
    """A chunk nobody recorded (planted, or left by a writer killed before its record) is not
    listed as it is, even when the split has no manifest yet."""
    (copy / "train" / "manifest.json").unlink()
    (copy / "train" / "written" / "ep0.json").unlink()
    report = prepare_split(ToySource(toy_episodes(2)), copy, "train", CFG, toy_components(), data_root="toy",
                           progress=False)
    assert report.rebuilt == {"ep0": "no record of the size and SHA-256 it was written with"}
    assert check_store(copy) == {"train": []}


def test_a_store_from_before_write_records_is_adopted_from_its_manifest(store, copy):
    shutil.rmtree(copy / "train" / "written")
    flip_tensor_byte(copy / "train" / "chunks" / "nolm.safetensors")
    report = prepare_split(ToySource(toy_episodes(2)), copy, "train", CFG, toy_components(), data_root="toy",
                           progress=False)
    assert list(report.rebuilt) == ["nolm"] and report.prepared == 1  # the others were checked, not redone
    assert check_store(copy) == {"train": []}
    assert sorted(p.name for p in (copy / "train" / "written").iterdir()) == sorted(
        p.name for p in (store / "train" / "written").iterdir())


def test_a_shard_finalizing_the_moment_another_writes_its_last_chunk_finds_its_record(tmp_path, monkeypatch):
    """Two shards share a split: the one that writes the last chunk and the one that finalizes
    may interleave, so a chunk must never be visible before its write record."""
    import finevln.prepare.store as store_module

    out = tmp_path / "s"
    prepare_split(ToySource(toy_episodes(2)), out, "train", CFG, toy_components(), data_root="toy", progress=False)
    split = SplitStore(out, "train")
    want = split.manifest()
    last = want["episodes"][-1]
    arrays, meta = read_chunk(out / "train" / last["chunk"])
    split.discard(last["episode_id"])
    real = store_module.atomic_write_bytes
    finalized = []

    def write_then_other_shard_finalizes(path, data):
        real(path, data)
        finalized.append(SplitStore(out, "train").finalize())  # the other shard, as the chunk appears

    monkeypatch.setattr(store_module, "atomic_write_bytes", write_then_other_shard_finalizes)
    split.write_episode(last["episode_id"], arrays, {k: v for k, v in meta.items() if k != "episode_id"})
    assert finalized and finalized[0] is not None
    assert finalized[0]["episodes"] == want["episodes"]
