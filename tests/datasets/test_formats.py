"""VLN-CE and LeRobot v2.1 formats, and the one reader on an InternData-N1 style folder
(written here in the layout FACTS.md gives), plus the reader's errors. No renderer needed."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest

from finevln.datasets import lerobot as lr
from finevln.core.episodes import Episode
from finevln.datasets.reader import EpisodeNotFoundError, open_dataset
from finevln.datasets.vlnce import build_vocab, episode_record, parse_episode, quaternion_to_yaw, read_split, write_split, yaw_to_quaternion


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, -2.5, math.pi - 1e-3])
def test_quaternion_round_trip(yaw):
    q = yaw_to_quaternion(yaw)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] == 0.0 and q[2] == 0.0
    assert abs(math.remainder(quaternion_to_yaw(q) - yaw, 2 * math.pi)) < 1e-9


def test_habitat_heading_convention():
    # Habitat's identity rotation faces -z, which is finevln yaw = 90 degrees
    assert abs(quaternion_to_yaw([0, 0, 0, 1]) - math.pi / 2) < 1e-12
    # a quarter turn left about +y faces -x: yaw = 180 degrees
    s = math.sqrt(0.5)
    assert abs(abs(quaternion_to_yaw([0, s, 0, s])) - math.pi) < 1e-9


def _episode(eid="7", scene="house_t000"):
    return Episode(eid, eid, scene, "train", "Walk past the red box and stop next to the plant.", (1.0, 0.0, 2.0), 0.4,
                   (4.0, 0.0, 2.5), 1.5, ((1.0, 0.0, 2.0), (4.0, 0.0, 2.5)), 3.1, (3, 5), ("red box", "plant"))


def test_vlnce_files_have_the_fields_vlnce_reads(tmp_path):
    ep = _episode()
    vocab = build_vocab([ep.instruction])
    rec = episode_record(ep, {w: i for i, w in enumerate(vocab)}, {"episode_index": 0})
    gt = {"7": {"locations": [[1.0, 0.0, 2.0], [2.0, 0.0, 2.0], [4.0, 0.0, 2.5]], "actions": [1, 1, 0]}}
    write_split(tmp_path, "train", [rec], gt, vocab)
    raw = json.loads(gzip.decompress((tmp_path / "episodes" / "train.json.gz").read_bytes()))
    assert set(raw) == {"episodes", "instruction_vocab"} and raw["instruction_vocab"]["word_list"][:2] == ["<PAD>", "<UNK>"]
    e = raw["episodes"][0]
    for key in ("episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "goals", "instruction",
                "reference_path", "info"):
        assert key in e
    assert isinstance(e["episode_id"], str) and e["goals"][0]["radius"] == 1.5
    words = raw["instruction_vocab"]["word_list"]
    assert [words[i] for i in e["instruction"]["instruction_tokens"]][:3] == ["walk", "past", "the"]
    records, gt_back, path = read_split(tmp_path, "train")
    back = parse_episode(records[0], "train", gt_back, str(path))
    # reference_path becomes the gt locations (what VLN-CE's nDTW uses); the rest round-trips
    assert back.reference_path == tuple(map(tuple, gt["7"]["locations"]))
    assert back.start_yaw == ep.start_yaw and back.landmark_names == ep.landmark_names
    assert back.goal_position == ep.goal_position and back.geodesic_distance == ep.geodesic_distance
    bad = dict(records[0])
    del bad["goals"]
    with pytest.raises(ValueError, match="episode 7.*goals"):
        parse_episode(bad, "train", None, "x.json.gz")


# --- an InternData-N1 style folder ---------------------------------------------------------

def _habitat_pose(x, z, heading, height):
    """Camera-to-world in Habitat's OpenGL camera axes: rotation about +y by ``heading``."""
    c, s = math.cos(heading), math.sin(heading)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    pose[:3, 3] = [x, height, z]
    return pose


@pytest.fixture
def interndata(tmp_path):
    """<root>/r2r/<scene>/ with 2 episodes of 4 frames, 125 cm camera, no boxes."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    root = tmp_path / "interndata"
    scene = root / "r2r" / "17DRP5sb8fy"
    rows = []
    for idx in range(2):
        headings = [0.0, 0.0, math.radians(15), math.radians(15)]
        xs = [0.0, 0.0, 0.0, -0.25 * math.sin(math.radians(15))]
        zs = [0.0, -0.25, -0.25, -0.25 - 0.25 * math.cos(math.radians(15))]
        poses = [_habitat_pose(x + idx, z, h, 1.25).reshape(-1).tolist() for x, z, h in zip(xs, zs, headings)]
        table = pa.table({"action": pa.array([1, 2, 1, 0], pa.int64()), "pose.125cm_0deg": pa.array(poses, pa.list_(pa.float64()))})
        path = lr.parquet_path(scene, idx)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for t in range(4):
            rgb = lr.frame_path(scene, idx, t, "rgb", "125cm_0deg", "jpg")
            rgb.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.full((48, 64, 3), 40 * t, np.uint8)).save(rgb)
            dep = lr.frame_path(scene, idx, t, "depth", "125cm_0deg", "png")
            dep.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.full((48, 64), 1000 * (t + 1), np.uint16)).save(dep)
        tasks = ["Walk forward and turn left.<INSTRUCTION_SEP>Go ahead, then left."] if idx == 0 else ["Go straight."]
        rows.append({"episode_index": idx, "length": 4, "tasks": tasks})
    (scene / "meta").mkdir(parents=True, exist_ok=True)
    (scene / "meta" / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return root


def test_reader_opens_interndata(interndata):
    ds = open_dataset(interndata, "r2r")
    assert ds.layout == "interndata"
    assert [e.episode_id for e in ds.episodes] == ["17DRP5sb8fy/000000/0", "17DRP5sb8fy/000000/1", "17DRP5sb8fy/000001/0"]
    first = ds.episode("17DRP5sb8fy/000000/0")
    assert first.instruction == "Walk forward and turn left." and ds.episode("17DRP5sb8fy/000000/1").instruction == "Go ahead, then left."
    # Habitat heading 0 faces -z: finevln yaw 90 degrees; position is the base (camera - 1.25 m)
    assert abs(first.start_yaw - math.pi / 2) < 1e-9
    np.testing.assert_allclose(first.start_position, (0.0, 0.0, 0.0), atol=1e-12)
    demo = ds.demonstration(first.episode_id)
    assert demo.actions.tolist() == [1, 2, 1, 0]
    np.testing.assert_allclose(demo.positions[1], [0.0, 0.0, -0.25], atol=1e-12)
    assert abs(demo.yaws[2] - (math.pi / 2 + math.radians(15))) < 1e-9  # turned left
    # OpenCV camera axes: z forward = (cos yaw, 0, -sin yaw), y down
    np.testing.assert_allclose(demo.poses[0][:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(demo.poses[0][:3, 1], [0.0, -1.0, 0.0], atol=1e-12)
    assert demo.boxes.shape == (4, 0, 4) and demo.visible.shape == (4, 0) and demo.entity_ids.shape == (0,)
    assert demo._rgb is None  # lazy
    assert demo.rgb.shape == (4, 48, 64, 3) and demo.depth.shape == (4, 48, 64)
    assert demo.depth[2, 0, 0] == pytest.approx(3.0)  # millimetres -> metres
    assert demo.intrinsics[0, 2] == 32.0 and demo.intrinsics[1, 2] == 24.0
    assert first.reference_path[0] == pytest.approx((0.0, 0.0, 0.0))
    assert len(first.reference_path) == 3  # the turn in place adds no point


def test_reader_errors_name_the_id_or_file(interndata):
    ds = open_dataset(interndata, "r2r")
    with pytest.raises(EpisodeNotFoundError, match="'nope'.*r2r"):
        ds.demonstration("nope")
    with pytest.raises(FileNotFoundError, match="no split 'val'.*r2r"):
        open_dataset(interndata, "val")
    scene = interndata / "r2r" / "17DRP5sb8fy"
    img = lr.frame_path(scene, 1, 2, "rgb", "125cm_0deg", "jpg")
    img.write_bytes(b"not a jpeg")
    demo = ds.demonstration("17DRP5sb8fy/000001/0")
    with pytest.raises(ValueError, match="episode_000001_2.jpg"):
        demo.rgb
    img.unlink()
    with pytest.raises(FileNotFoundError, match="episode_000001_2.jpg"):
        ds.demonstration("17DRP5sb8fy/000001/0").rgb
    pq_path = lr.parquet_path(scene, 1)
    pq_path.write_bytes(b"PAR1 garbage")
    with pytest.raises(ValueError, match="episode_000001.parquet.*not a readable parquet"):
        ds.demonstration("17DRP5sb8fy/000001/0")
    pq_path.unlink()
    with pytest.raises(FileNotFoundError, match="episode_000001.parquet"):
        ds.demonstration("17DRP5sb8fy/000001/0")
    with pytest.raises(FileNotFoundError, match="episode_000001.parquet"):
        open_dataset(interndata, "r2r")  # opening reads every trajectory's poses


def test_lerobot_writer_layout(tmp_path):
    scene = tmp_path / "scene"
    n, e = 3, 2
    rgb = [np.full((8, 10, 3), 50 * t, np.uint8) for t in range(n)]
    depth = [np.full((8, 10), 1.2345 * (t + 1), np.float32) for t in range(n)]
    lr.write_frames(scene, 5, rgb, depth, rgb_format="png")
    cols = {"action": [1, 3, 0], "pose": np.stack([np.eye(4)] * n), "position": np.zeros((n, 3)), "yaw": [0.0, 0.1, 0.2],
            "entity_ids": np.array([4, 9]), "boxes": np.ones((n, e, 4), np.float32), "visible": np.ones((n, e), bool)}
    path = lr.write_parquet(scene, 5, cols)
    assert path == scene / "data" / "chunk-000" / "episode_000005.parquet"
    table = lr.read_parquet(path)
    assert table["action"].tolist() == [1, 3, 0] and table["pose.150cm_0deg"].shape == (n, 16)
    assert table["entity_ids"].shape == (n, e) and table["boxes"].shape == (n, e * 4)
    assert table["frame_index"].tolist() == [0, 1, 2] and table["episode_index"].tolist() == [5, 5, 5]
    d = lr.load_depth_frames([lr.frame_path(scene, 5, 1, "depth", "150cm_0deg", "png")])
    assert d[0, 0, 0] == pytest.approx(2.469, abs=1e-6)  # millimetre precision
    assert lr.load_rgb_frames([lr.frame_path(scene, 5, 2, "rgb", "150cm_0deg", "png")])[0, 0, 0, 0] == 100
    lr.write_scene_meta(scene, [{"episode_index": 5, "length": 3, "tasks": ["go"]}], {"action": {}})
    info = json.loads((scene / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_frames"] == 3
    assert lr.read_jsonl(scene / "meta" / "episodes.jsonl") == [{"episode_index": 5, "length": 3, "tasks": ["go"]}]
    assert not list(scene.rglob("*.tmp"))


# habitat-lab 0.3.3 VLNEpisode's fields (issue 13): the keys its VLNDatasetV1.from_json
# accepts in an episode; written here because habitat-lab cannot be installed in CI.
HABITAT_VLNEPISODE_FIELDS = {"episode_id", "scene_id", "scene_dataset_config", "additional_obj_config_paths",
                             "start_position", "start_rotation", "info", "goals", "start_room", "shortest_paths",
                             "reference_path", "instruction", "trajectory_id"}


def test_episode_files_hold_only_vlnepisode_fields_and_the_reader_finds_the_extras(tmp_path):
    ep = _episode()
    vocab = build_vocab([ep.instruction])
    extras = {"episode_index": 3, "num_frames": 12, "camera": "cam0", "rgb_format": "jpg",
              "landmark_phrases": ["the sofa"], "entities": [{"name": "sofa"}]}
    write_split(tmp_path, "train", [episode_record(ep, {w: i for i, w in enumerate(vocab)}, extras)], {}, vocab)
    raw = json.loads(gzip.decompress((tmp_path / "episodes" / "train.json.gz").read_bytes()))
    e = raw["episodes"][0]
    assert set(e) <= HABITAT_VLNEPISODE_FIELDS, sorted(set(e) - HABITAT_VLNEPISODE_FIELDS)
    assert e["info"]["start_yaw"] == ep.start_yaw and e["info"]["episode_index"] == 3
    records, _, path = read_split(tmp_path, "train")
    assert records[0]["episode_index"] == 3 and records[0]["landmark_phrases"] == ["the sofa"]
    back = parse_episode(records[0], "train", {}, str(path))
    assert back.start_yaw == ep.start_yaw and back.landmark_ids == ep.landmark_ids and back.split == ep.split


def test_episode_files_in_the_old_layout_still_read(tmp_path):
    ep = _episode()
    vocab = build_vocab([ep.instruction])
    old = episode_record(ep, {w: i for i, w in enumerate(vocab)}, {"episode_index": 5})  # extras at the top level
    (tmp_path / "episodes").mkdir()
    (tmp_path / "episodes" / "train.json.gz").write_bytes(
        gzip.compress(json.dumps({"episodes": [old], "instruction_vocab": {"word_list": vocab}}).encode()))
    records, _, path = read_split(tmp_path, "train")
    back = parse_episode(records[0], "train", {}, str(path))
    assert records[0]["episode_index"] == 5 and back.start_yaw == ep.start_yaw
    assert back.landmark_names == ep.landmark_names
