"""The generator on a tiny benchmark: the expert replayed through the env scores SR = 1 and
nDTW > 0.95 on every split, every instruction landmark is seen, reruns resume, errors are
clear."""

from __future__ import annotations

import json

import numpy as np
import pytest

from finevln.core.config import ConfigError, from_dict
from finevln.datasets import lerobot as lr
from finevln.envs.miniworld.generate import SPLITS, GenerateConfig, generate_dataset, plan_units, record_path
from finevln.datasets.reader import open_dataset
from finevln.datasets.vlnce import default_success_distance
from finevln.core.actions import Action
from finevln.eval.metrics import episode_metrics

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_benchmark")
    summary = generate_dataset(root, GenerateConfig.tiny(), progress=False)
    return root, summary


def test_layout_and_summary(tiny_root):
    root, summary = tiny_root
    for split in SPLITS:
        assert (root / "episodes" / f"{split}.json.gz").exists() and (root / "episodes" / f"{split}_gt.json.gz").exists()
        s = summary["splits"][split]
        assert s["episodes"] == 4 if split == "train" else s["episodes"] == 2
        assert sum(s["failed"].values()) == 0
    assert sorted(p.name for p in (root / "scenes").iterdir()) == ["house_t000.json", "house_t001.json", "house_u000.json"]
    meta = root / "trajectories" / "train" / "house_t000" / "meta"
    assert [r["episode_index"] for r in lr.read_jsonl(meta / "episodes.jsonl")] == [0, 1]
    assert json.loads((meta / "info.json").read_text())["codebase_version"] == "v2.1"
    assert json.loads((root / "dataset.json").read_text()) == summary
    assert default_success_distance(root) == 1.5
    # val_seen reuses the train houses, val_unseen does not
    seen = {e.scene_id for e in open_dataset(root, "val_seen").episodes}
    unseen = {e.scene_id for e in open_dataset(root, "val_unseen").episodes}
    assert seen <= {"house_t000", "house_t001"} and unseen == {"house_u000"}
    assert not list(root.rglob("*.tmp"))


def test_expert_replay_scores_perfectly_on_every_split(tiny_root, sim_env_tiny):
    root, _ = tiny_root
    env = sim_env_tiny
    threshold = default_success_distance(root)
    for split in SPLITS:
        ds = open_dataset(root, split)
        for ep in ds.episodes:
            demo = ds.demonstration(ep.episode_id)
            assert demo.actions[-1] == Action.STOP and len(demo.actions) == demo.num_frames == len(demo.positions)
            obs = env.reset(ep)
            assert np.array_equal(obs.rgb.shape, demo.rgb[0].shape)
            positions, distances = [obs.position], [env.geodesic_distance()]
            for a in demo.actions[:-1]:
                obs = env.step(int(a))
                positions.append(obs.position)
                distances.append(env.geodesic_distance())
            env.step(Action.STOP)
            np.testing.assert_allclose(np.asarray(positions), demo.positions, atol=1e-9)
            m = episode_metrics(np.asarray(positions), distances, ep.reference_path, ep.geodesic_distance,
                                called_stop=env.stopped, success_distance=threshold)
            assert m["SR"] == 1.0, (ep.episode_id, m)
            assert m["nDTW"] > 0.95, (ep.episode_id, m)
            assert m["SPL"] > 0.5


def test_frames_and_boxes_match_the_env(tiny_root, sim_env_tiny):
    root, _ = tiny_root
    ds = open_dataset(root, "train")
    ep = ds.episodes[0]
    demo = ds.demonstration(ep.episode_id)
    obs = sim_env_tiny.reset(ep)
    assert np.abs(demo.depth[0] - obs.depth).max() < 0.002  # millimetre PNG
    assert np.abs(demo.rgb[0].astype(int) - obs.rgb.astype(int)).mean() < 6  # JPEG 95
    np.testing.assert_array_equal(demo.boxes[0], obs.boxes)
    np.testing.assert_array_equal(demo.visible[0], obs.visible)
    np.testing.assert_allclose(demo.poses[0], obs.pose)
    assert demo.entity_names == tuple(ds.scene(ep.scene_id).entity(int(i)).name for i in demo.entity_ids)
    assert demo.waypoints is not None and demo.waypoints.shape == (demo.num_frames, 3)


def test_every_instruction_landmark_is_seen(tiny_root):
    root, summary = tiny_root
    hidden = total = 0
    for split in SPLITS:
        ds = open_dataset(root, split)
        for ep in ds.episodes:
            assert 1 <= len(ep.landmark_ids) <= 3 and len(ep.landmark_names) == len(ep.landmark_ids)
            demo = ds.demonstration(ep.episode_id)
            col = {int(e): j for j, e in enumerate(demo.entity_ids)}
            for lm, name in zip(ep.landmark_ids, ep.landmark_names):
                assert demo.visible[:, col[lm]].any(), (ep.episode_id, name)
                assert demo.entity_names[col[lm]] == name
                hidden += int(not demo.visible[0, col[lm]])
                total += 1
            assert ep.instruction and ep.instruction[0].isupper()
    reported = sum(s["not_visible_at_start"] for s in summary["splits"].values())
    assert reported == hidden
    assert hidden / total >= 0.4


def test_rerun_resumes_without_redoing_or_tearing(tiny_root, tmp_path, monkeypatch):
    root, _ = tiny_root
    cfg = GenerateConfig.tiny()
    units = plan_units(cfg)
    victim = units[1]
    before = json.loads(record_path(root, victim).read_text())
    parquet = lr.parquet_path(root / "trajectories" / victim.split / victim.scene_id, victim.index)
    table_before = lr.read_parquet(parquet)
    # simulate an interruption in the middle of that episode: its record and parquet are gone
    record_path(root, victim).unlink()
    parquet.unlink()
    from finevln.envs.miniworld import generate_worker

    calls = []
    real = generate_worker._run
    monkeypatch.setattr(generate_worker, "_run", lambda u: calls.append(u.episode_id) or real(u))
    generate_dataset(root, cfg, progress=False)
    assert calls == [victim.episode_id]  # only the unfinished episode ran again
    assert json.loads(record_path(root, victim).read_text()) == before
    after = lr.read_parquet(parquet)
    for k in table_before:
        np.testing.assert_array_equal(table_before[k], after[k])
    # a crash while writing leaves no torn files and no finished marker
    record_path(root, victim).unlink()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(lr, "write_parquet", boom)
    with pytest.raises(RuntimeError, match=f"{victim.episode_id}.*disk full"):
        generate_dataset(root, cfg, progress=False)
    assert not record_path(root, victim).exists()
    assert not list(root.rglob("*.tmp"))
    monkeypatch.undo()
    generate_dataset(root, cfg, progress=False)
    assert json.loads(record_path(root, victim).read_text()) == before


def test_rerun_with_another_config_is_refused(tiny_root):
    root, _ = tiny_root
    with pytest.raises(ConfigError, match="different config"):
        generate_dataset(root, GenerateConfig.tiny(seed=5), progress=False)


def test_the_unseen_split_grows_without_touching_existing_episodes(tmp_path):
    small = GenerateConfig.tiny(train_houses=1, train_episodes_per_house=1, val_seen_episodes=0,
                                val_unseen_houses=1, val_unseen_episodes_per_house=1)
    generate_dataset(tmp_path, small, progress=False)
    kept = {p: p.read_bytes() for p in (tmp_path / "_generate").rglob("*.json")}
    frames = {p: p.stat().st_mtime_ns for p in (tmp_path / "trajectories").rglob("*.png")}
    grown = GenerateConfig.tiny(train_houses=1, train_episodes_per_house=1, val_seen_episodes=0,
                                val_unseen_houses=2, val_unseen_episodes_per_house=2)
    summary = generate_dataset(tmp_path, grown, progress=False)
    assert summary["splits"]["val_unseen"]["episodes"] + sum(summary["splits"]["val_unseen"]["failed"].values()) == 4
    assert summary["splits"]["val_unseen"]["scenes"] >= 1 and summary["splits"]["train"]["episodes"] == 1
    assert all(p.read_bytes() == b for p, b in kept.items())  # finished units are not redone
    assert all(p.stat().st_mtime_ns == t for p, t in frames.items())
    # the grown root equals one generated at that size from scratch (same unit seeds)
    fresh = generate_dataset(tmp_path / "fresh", grown, progress=False)
    assert fresh["splits"] == summary["splits"]
    # shrinking, or growing with any other field changed, is still refused
    with pytest.raises(ConfigError, match="different config"):
        generate_dataset(tmp_path, small, progress=False)
    with pytest.raises(ConfigError, match="different config"):
        generate_dataset(tmp_path, GenerateConfig.tiny(train_houses=1, train_episodes_per_house=1, val_seen_episodes=0,
                                                       val_unseen_houses=3, val_unseen_episodes_per_house=2, seed=9),
                         progress=False)


def _files(root, *parts):
    """{relative path: bytes} of every file under root/part (a folder) or matching it (a glob)."""
    out = {}
    for part in parts:
        for p in sorted(root.glob(part)):
            for f in ([p] if p.is_file() else p.rglob("*")):
                if f.is_file():
                    out[str(f.relative_to(root))] = f.read_bytes()
    return out


TRAIN_AND_UNSEEN = ("episodes/train*", "episodes/val_unseen*", "trajectories/train", "trajectories/val_unseen", "scenes",
                    "_generate/train", "_generate/val_unseen")


def test_a_larger_val_seen_leaves_train_and_val_unseen_byte_identical(tmp_path):
    """val_seen N -> M > N: every train / val_unseen file is the same byte for byte, the first N
    val_seen episodes are the same episodes (and frames), and the train split's identity is kept."""
    n, m = 2, 5
    small, large = GenerateConfig.tiny(val_seen_episodes=n), GenerateConfig.tiny(val_seen_episodes=m)
    a = generate_dataset(tmp_path / "n", small, progress=False)
    b = generate_dataset(tmp_path / "m", large, progress=False)
    assert _files(tmp_path / "n", *TRAIN_AND_UNSEEN) == _files(tmp_path / "m", *TRAIN_AND_UNSEEN)
    assert len(_files(tmp_path / "n", *TRAIN_AND_UNSEEN)) > 20
    assert a["splits"]["train"] == b["splits"]["train"] and a["splits"]["val_unseen"] == b["splits"]["val_unseen"]
    assert b["splits"]["val_seen"]["episodes"] + sum(b["splits"]["val_seen"]["failed"].values()) == m
    seen_n, seen_m = (open_dataset(tmp_path / d, "val_seen") for d in ("n", "m"))
    assert len(seen_n.episodes) == n
    assert list(seen_m.episodes[:n]) == list(seen_n.episodes)  # the same episodes first, in the same order
    for ep in seen_n.episodes:  # and the same demonstrations (parquet, frames)
        d_n, d_m = seen_n.demonstration(ep.episode_id), seen_m.demonstration(ep.episode_id)
        assert np.array_equal(d_n.actions, d_m.actions) and np.array_equal(d_n.rgb, d_m.rgb)
    assert _files(tmp_path / "n", "_generate/val_seen") == {k: v for k, v in _files(tmp_path / "m", "_generate/val_seen").items()
                                                            if k in _files(tmp_path / "n", "_generate/val_seen")}
    # the data's identity: one hash per split; only val_seen's (and the whole root's) changed
    assert a["split_hashes"]["train"] == b["split_hashes"]["train"]
    assert a["split_hashes"]["val_unseen"] == b["split_hashes"]["val_unseen"]
    assert a["split_hashes"]["val_seen"] != b["split_hashes"]["val_seen"] and a["config_hash"] != b["config_hash"]
    assert small.split_hashes()["train"] == GenerateConfig.tiny(val_unseen_houses=3).split_hashes()["train"]
    assert small.split_hashes()["train"] != GenerateConfig.tiny(train_episodes_per_house=3).split_hashes()["train"]
    # growing the small root in place gives the large one (a rerun of `finevln generate` with the new count)
    grown = generate_dataset(tmp_path / "n", large, progress=False)
    assert grown == b
    assert _files(tmp_path / "n", "episodes", "trajectories", "scenes") == _files(tmp_path / "m", "episodes", "trajectories", "scenes")
    record = json.loads((tmp_path / "n" / "generate_config.json").read_text())
    assert record["grown_from"] == [a["config_hash"]] and record["split_hashes"] == large.split_hashes()
    with pytest.raises(ConfigError, match="val_seen_episodes"):  # shrinking is refused
        generate_dataset(tmp_path / "n", small, progress=False)


def test_val_seen_is_spread_round_robin_over_the_train_houses():
    units = [u for u in plan_units(GenerateConfig.tiny(train_houses=3, val_seen_episodes=7)) if u.split == "val_seen"]
    assert [(u.scene_id[-1], u.index) for u in units] == [("0", 0), ("1", 0), ("2", 0), ("0", 1), ("1", 1), ("2", 1), ("0", 2)]
    assert GenerateConfig().val_seen_episodes >= 100


@pytest.mark.parametrize(
    "data, match",
    [
        ({"width": 0}, "width"),
        ({"house": {"min_rooms": 0}}, "min_rooms"),
        ({"house": {"min_landmarks": 8, "max_landmarks": 8, "max_entities_per_room": 2}}, "more landmarks than fit"),
        ({"rgb_format": "gif"}, "rgb_format"),
        ({"route": {"min_landmarks": 0}}, "route.min_landmarks"),
        ({"trian_houses": 3}, "unknown field.*trian_houses"),
    ],
)
def test_bad_config_values(data, match):
    with pytest.raises(ConfigError, match=match):
        from_dict(GenerateConfig, data, "generate")


@pytest.mark.distributed
def test_worker_processes_give_the_same_episodes(tmp_path, tiny_root):
    root, _ = tiny_root
    cfg = GenerateConfig.tiny(workers=2, val_seen_episodes=0, val_unseen_houses=0, train_houses=1)
    generate_dataset(tmp_path, cfg, progress=False)
    for u in plan_units(cfg):
        assert json.loads(record_path(tmp_path, u).read_text()) == json.loads(record_path(root, u).read_text())


@pytest.fixture(scope="module")
def sim_env_tiny(tiny_root):
    from finevln.envs import make_env

    env = make_env(tiny_root[0], width=64, height=64)
    yield env
    env.close()


def test_cli_generate_and_show(tmp_path, capsys):
    from PIL import Image

    from finevln.cli import main

    out = tmp_path / "cli"
    rc = main(["generate", "--out", str(out), "--preset", "tiny", "--no-progress", "train_houses=1",
               "train_episodes_per_house=1", "val_seen_episodes=0", "val_unseen_houses=0", "house.max_rooms=2"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "train: 1 episodes in 1 houses" in printed
    ds = open_dataset(out, "train")
    assert len(ds) == 1
    png = tmp_path / "show.png"
    assert main(["show", "--data", str(out), "--split", "train", "--episode", ds.episodes[0].episode_id, "--out", str(png), "--frames", "4"]) == 0
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 600 and im.size[1] > 500
    assert main(["generate", "--out", str(tmp_path / "bad"), "--preset", "tiny", "width=-1"]) == 2
    assert "width" in capsys.readouterr().err
    # an unknown episode is one line naming it (exit 2), not a traceback
    assert main(["show", "--data", str(out), "--split", "train", "--episode", "no-such-episode"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "no-such-episode" in err[0]


def test_cli_config_layers(tmp_path):
    import argparse

    from finevln.cli.generate import build_config

    yaml_path = tmp_path / "gen.yaml"
    yaml_path.write_text("train_houses: 3\nhouse:\n  max_rooms: 3\nroute:\n  max_landmarks: 2\n")
    args = argparse.Namespace(preset="tiny", config=str(yaml_path), overrides=["house.max_rooms=2", "width=80"])
    cfg = build_config(args)
    assert cfg.train_houses == 3 and cfg.house.max_rooms == 2 and cfg.route.max_landmarks == 2
    assert cfg.width == 80 and cfg.height == 64  # the rest from the tiny preset
    assert cfg.house.min_landmarks == 4
    with pytest.raises(ConfigError, match="house.max_rooms"):
        build_config(argparse.Namespace(preset="tiny", config=None, overrides=["house.max_rooms=1", "house.min_rooms=2"]))


def test_one_room_preset_makes_single_room_one_landmark_episodes(tmp_path):
    # the easier variant of results/superseded/budget_table_one_room, at a few episodes
    cfg = GenerateConfig.one_room(train_houses=2, train_episodes_per_house=2, val_seen_episodes=1, val_unseen_houses=1,
                                  val_unseen_episodes_per_house=2, width=64, height=64, workers=0)
    summary = generate_dataset(tmp_path, cfg, progress=False)
    assert all(sum(s["failed"].values()) == 0 for s in summary["splits"].values())
    for scene in (tmp_path / "scenes").iterdir():
        assert len(json.loads(scene.read_text())["rooms"]) == 1
    for split in SPLITS:
        for e in open_dataset(tmp_path, split).episodes:
            path = sum(float(np.linalg.norm(np.subtract(a, b))) for a, b in zip(e.reference_path, e.reference_path[1:]))
            assert 2.5 - 0.3 <= path <= 8.0 + 1.0, (e.episode_id, path)


def test_a_failed_frame_write_leaves_no_temporary_file(tmp_path):
    """A full disk (here: a file-size limit, the same failed write) while writing a frame."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent(f"""
        import resource, signal
        from pathlib import Path
        from finevln.datasets.lerobot import write_frame_bytes
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, resource.RLIM_INFINITY))
        try:
            write_frame_bytes(Path({str(tmp_path)!r}) / "frame.png", b"x" * 4096)
        except OSError as e:
            print("failed", e.errno)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.startswith("failed"), out.stderr
    assert list(tmp_path.iterdir()) == []


def test_rerun_removes_temporary_files_of_a_dead_writer(tmp_path):
    import subprocess
    import sys

    cfg = GenerateConfig.tiny(train_houses=1, train_episodes_per_house=1, val_seen_episodes=0, val_unseen_houses=0)
    generate_dataset(tmp_path, cfg, progress=False)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / "episodes" / f".train.json.gz.{int(dead.stdout)}.tmp"
    stale.write_bytes(b"")
    live = tmp_path / "episodes" / ".train.json.gz.1.abcd.tmp"  # pid 1 (init) is alive
    live.write_bytes(b"")
    generate_dataset(tmp_path, cfg, progress=False)
    assert not stale.exists() and live.exists()


def test_shared_start_groups_share_the_pose_and_split_the_goals(tmp_path):
    cfg = GenerateConfig.tiny(train_houses=1, train_episodes_per_house=4, val_seen_episodes=0, val_unseen_houses=0,
                              shared_start=2)
    assert "shared_start" in cfg.identity() and "shared_start" not in GenerateConfig.tiny().identity()
    summary = generate_dataset(tmp_path, cfg, progress=False)
    eps = {e.episode_id: e for e in open_dataset(tmp_path, "train").episodes}
    assert summary["splits"]["train"]["episodes"] == len(eps) >= 2
    groups: dict[int, list] = {}
    for e in eps.values():
        groups.setdefault(int(e.episode_id.rsplit("-", 1)[1]) // 2, []).append(e)
    pairs = [g for g in groups.values() if len(g) == 2]
    assert pairs, f"no complete pair generated: {summary['splits']['train']}"
    for a, b in pairs:
        assert np.allclose(a.start_position, b.start_position) and a.start_yaw == pytest.approx(b.start_yaw)
        assert a.landmark_ids[-1] != b.landmark_ids[-1]  # different goals from the same first view
        assert a.instruction != b.instruction
    with pytest.raises(ConfigError, match="shared_start"):
        GenerateConfig.tiny(shared_start=0)
