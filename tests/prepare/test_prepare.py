import filecmp
from pathlib import Path

import numpy as np
import pytest

from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions
from finevln.prepare.parsing import ParserConfig
from finevln.prepare.pipeline import PrepareConfig, prepare_split, shard_block
from finevln.prepare.store import SplitStore, StoreError, read_chunk
from finevln.prepare.targets import TargetConfig, pool_patches

from prep_helpers import ToySource, tiny_tower, toy_components, toy_episodes

CFG = PrepareConfig(targets=TargetConfig(max_slots=2, grid_hw=(8, 8)), parser=ParserConfig(name="gt"))


class CountingTeacher:
    """Wraps f_enc and counts the frames it encodes."""

    def __init__(self, inner):
        self.inner, self.frames = inner, 0
        self.dim, self.grid_hw, self.identity = inner.dim, inner.grid_hw, inner.identity

    def encode(self, rgb):
        self.frames += len(rgb)
        return self.inner.encode(rgb)


def _tree(path: Path) -> dict[str, bytes]:
    """The store's artefacts (the output lock of an unsharded run is not one)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file() and not p.name.startswith(".finevln")}


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    teacher = CountingTeacher(tiny_tower())
    source = ToySource(toy_episodes(3), corrupt=("ep2",))
    report = prepare_split(source, out, "train", CFG, toy_components(semantic=teacher), data_root="toy", progress=False)
    return out, report, teacher, source


def test_manifest_counts_and_skips(full):
    out, report, teacher, source = full
    m = report.manifest
    assert m is not None and (out / "train" / "manifest.json").exists()
    c = m["counts"]
    assert c["episodes_total"] == 5 and c["episodes_kept"] == 4
    assert c["episodes_skipped"] == {"corrupt_frames": 1}
    assert "truncated" in m["skipped_episodes"][0]["detail"] and m["skipped_episodes"][0]["episode_id"] == "ep2"
    assert c["episode_flags"]["no_landmark"] == 1 and c["episode_flags"]["landmarks_beyond_max_slots"] == 1
    assert c["targets"]["instructions_without_landmark"] == 1
    assert c["targets"]["landmarks_dropped_beyond_max_slots"] == 1  # "many" names 3, the store holds 2
    assert all(sum(d.values()) == c["steps"] for d in c["targets"]["per_slot"])
    assert c["frames"] == sum(e["num_frames"] for e in m["episodes"]) == c["steps"]
    assert c["counterfactual"]["negatives"] > 0
    sims = c["negative_similarity"]  # how hard the negatives are, for the user
    assert sims["counterfactual"]["n"] == c["counterfactual"]["negatives"] and sims["cross_episode"]["n"] > 0
    for s in sims.values():
        assert -1.0 <= s["p10"] <= s["p50"] <= s["p90"] <= 1.0
    assert set(m["identities"]) >= {"parser", "detector", "semantic_teacher", "geometry_teacher", "world_model"}
    # f_enc ran once per demonstration frame, plus once per kept counterfactual frame.
    assert teacher.frames == c["frames"] + c["counterfactual"]["negatives"]


def test_chunk_contents_follow_the_rules(full):
    out, report, _, _ = full
    arrays, meta = read_chunk(SplitStore(out, "train").chunk_path("ep0"))
    n = meta["num_frames"]
    assert arrays["semantic"].dtype == np.float16 and arrays["semantic"].shape[:2] == (n, 64)
    assert meta["phrases"] == ["red box", "blue ball"]
    # y = masked mean of f_enc(o_t+) over B_{t+, j(i)} (float16 storage tolerance).
    ok = arrays["positive_frame"] >= 0
    assert ok.any()
    y = pool_patches(arrays["semantic"][arrays["positive_frame"][ok]], arrays["positive_patch_mask"][ok])
    assert np.allclose(arrays["positive"][ok].astype(np.float32), y, atol=2e-3)
    # Future frames are at or after t+ = min(t + 10, T).
    t = np.arange(n)[:, None]
    ff = arrays["future_frame"]
    assert ((ff == -1) | (ff >= np.minimum(t + 10, n - 1))).all()
    # Counterfactual negatives only after divergence.
    cfc = CounterfactualConfig()
    for step in range(n):
        seq, keep_from = counterfactual_actions(arrays["actions"], step, cfc)
        for k in np.nonzero(arrays["counterfactual_valid"][step])[0]:
            assert arrays["counterfactual_step"][step, k] > step + keep_from
    nolm, _ = read_chunk(SplitStore(out, "train").chunk_path("nolm"))
    assert not nolm["landmark_valid"].any() and (nolm["positive_frame"] == -1).all()
    assert not nolm["counterfactual_valid"].any() and len(nolm["instruction_ids"]) > 3


def test_interrupted_run_resumes_to_identical_bytes(full, tmp_path):
    ref, _, _, _ = full

    class Interrupting(ToySource):
        def demonstration(self, episode_id):
            if self.loads == 2:
                raise KeyboardInterrupt  # as Ctrl-C or a dying job would
            return super().demonstration(episode_id)

    comps = toy_components()
    with pytest.raises(KeyboardInterrupt):
        prepare_split(Interrupting(toy_episodes(3), corrupt=("ep2",)), tmp_path, "train", CFG, comps,
                      data_root="toy", progress=False)
    assert not (tmp_path / "train" / "manifest.json").exists()
    assert len(list((tmp_path / "train" / "chunks").iterdir())) == 2
    source = ToySource(toy_episodes(3), corrupt=("ep2",))
    report = prepare_split(source, tmp_path, "train", CFG, comps, data_root="toy", progress=False)
    assert report.done_before == 2 and source.loads == 3  # only the rest was prepared
    assert _tree(tmp_path) == _tree(ref)


def test_shards_together_equal_one_run(full, tmp_path):
    ref, _, _, _ = full
    comps = toy_components()
    ids = [e.episode_id for e in toy_episodes(3)]
    assert sum((shard_block(ids, (i, 3)) for i in range(3)), []) == ids
    r0 = prepare_split(ToySource(toy_episodes(3), ("ep2",)), tmp_path, "train", CFG, comps, data_root="toy",
                       shard=(1, 2), progress=False)
    assert r0.manifest is None  # the other shard is not done yet
    r1 = prepare_split(ToySource(toy_episodes(3), ("ep2",)), tmp_path, "train", CFG, comps, data_root="toy",
                       shard=(0, 2), progress=False)
    assert r1.manifest is not None
    assert _tree(tmp_path) == _tree(ref)


def test_resume_with_another_config_is_refused(full, tmp_path):
    comps = toy_components(world_model=False)
    prepare_split(ToySource(toy_episodes(1)), tmp_path, "train", CFG, comps, progress=False, max_episodes=1)
    other = PrepareConfig(targets=TargetConfig(max_slots=3), parser=ParserConfig(name="gt"))
    with pytest.raises(StoreError, match="different config"):
        prepare_split(ToySource(toy_episodes(1)), tmp_path, "train", other, comps, progress=False)


def test_detector_failure_is_a_counted_skip_and_endpoint_down_aborts(tmp_path):
    comps = toy_components(world_model=False)

    def bad_parse(ep):
        if ep.episode_id == "ep0":
            raise ValueError("answer is not a JSON list")
        if ep.episode_id == "ep1":
            raise RuntimeError("llm parser: http://127.0.0.1:9 failed after 4 tries: endpoint unreachable")
        return ["red box"]

    comps.parse = bad_parse
    with pytest.raises(RuntimeError, match="unreachable"):
        prepare_split(ToySource(toy_episodes(2)), tmp_path, "train", CFG, comps, progress=False)
    skip = SplitStore(tmp_path, "train").skip_path("ep0")
    assert skip.exists() and "JSON" in skip.read_text()  # finished work (the skip record) is kept


@pytest.mark.sim
def test_prepare_on_a_miniworld_house(tmp_path):
    from finevln.worldmodels import SimulatorWorldModel
    from finevln.prepare.store import check_store

    from prep_helpers import MW_ROUTE, miniworld_house, record_demo

    env, episode, names = miniworld_house(tmp_path / "data")
    demo = record_demo(env, episode, MW_ROUTE, names)

    class Source:
        episodes = [episode]

        def demonstration(self, episode_id):
            return demo

    comps = toy_components(world_model=False)
    comps.world_model = SimulatorWorldModel(env)
    report = prepare_split(Source(), tmp_path / "store", "train", CFG, comps, data_root=tmp_path / "data", progress=False)
    c = report.manifest["counts"]
    assert c["episodes_kept"] == 1 and c["frames"] == len(MW_ROUTE)
    assert c["targets"]["per_slot"][0]["supervised"] > 0 and c["counterfactual"]["negatives"] > 0
    assert check_store(tmp_path / "store") == {"train": []}
    arrays, meta = read_chunk(SplitStore(tmp_path / "store", "train").chunk_path("mw0"))
    assert meta["phrases"] == [names[0], names[2]] and meta["entity_ids"][0] == 0


def test_cli_config_flags_and_shards(tmp_path, monkeypatch):
    import argparse

    from finevln.cli.prepare import add_arguments, build_config, parse_shard
    from finevln.core.config import ConfigError
    from finevln.prepare.pipeline import hashed_config
    from finevln.core.config import to_dict

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--data", "d", "--out", str(tmp_path), "--parser", "rules", "--max-slots", "10",
                         "--world-model", "none", "--set", "targets.future_offset=7"])
    cfg = build_config(args)
    assert cfg.targets.max_slots == 10 and cfg.targets.future_offset == 7 and cfg.world_model == "none"
    assert cfg.parser.cache == str(tmp_path / "parse_cache.jsonl")
    assert "cache" not in hashed_config(to_dict(cfg))["parser"]  # a cache path does not change results
    with pytest.raises(ConfigError, match="known"):
        build_config(p.parse_args(["--data", "d", "--out", "o", "--world-model", "nanowm"]))
    with pytest.raises(ConfigError, match="unknown field"):
        build_config(p.parse_args(["--data", "d", "--out", "o", "--set", "targets.k=3"]))
    assert parse_shard("1/4") == (1, 4)
    with pytest.raises(ValueError, match="i/N"):
        parse_shard("1-4")
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "3")
    assert parse_shard(None) == (2, 3)  # torchrun: one shard per rank


def test_malformed_llm_answer_is_a_counted_skip(tmp_path):
    import http.server
    import json as _json
    import threading

    from finevln.prepare.parsing import LLMParser
    from finevln.prepare.pipeline import parse_with

    class Garbage(http.server.BaseHTTPRequestHandler):
        def do_POST(self):
            self.rfile.read(int(self.headers["Content-Length"]))
            body = _json.dumps({"choices": [{"message": {"content": "Sure! The landmarks are a box"}}]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Garbage)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        parser = LLMParser(f"http://127.0.0.1:{server.server_port}", "tiny", retries=0, on_failure="skip", timeout_s=5)
        comps = toy_components(world_model=False)
        comps.parse = parse_with(parser)
        report = prepare_split(ToySource(toy_episodes(1)), tmp_path, "train", CFG, comps, progress=False)
    finally:
        server.shutdown()
    m = report.manifest
    assert m["counts"]["episodes_skipped"] == {"parser_error": 3} and m["counts"]["episodes_kept"] == 0
    assert "invalid_answer" in m["skipped_episodes"][0]["detail"]


def test_a_grown_split_keeps_its_prepared_episodes_and_prepares_the_new_ones(tmp_path):
    """A data root whose val_seen grew (finevln generate's GROWABLE counts): the same episodes
    first, in the same order, then new ones; any other change of the list is still refused."""
    from prep_helpers import make_episode

    comps = toy_components(world_model=False)
    first = toy_episodes(1)
    prepare_split(ToySource(first), tmp_path, "train", CFG, comps, data_root="toy", progress=False)
    kept = {p.name: p.read_bytes() for p in (tmp_path / "train" / "chunks").iterdir()}
    grown = ToySource([*first, make_episode("ep9", start=(0.3, 0.0, 0.1))])
    report = prepare_split(grown, tmp_path, "train", CFG, comps, data_root="toy", progress=False)
    assert report.done_before == len(first) and grown.loads == 1  # only the new episode is prepared
    assert [e["episode_id"] for e in report.manifest["episodes"]][-1] == "ep9"
    assert all((tmp_path / "train" / "chunks" / name).read_bytes() == b for name, b in kept.items())
    with pytest.raises(StoreError, match="episode list"):  # not an extension: the first episodes differ
        prepare_split(ToySource(toy_episodes(2)), tmp_path, "train", CFG, comps, data_root="toy", progress=False)
