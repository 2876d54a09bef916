"""Habitat data without the simulator: R2R-CE and RxR-CE episode files in VLN-CE's layouts
(role files, multilingual text), bad input (unknown split or role, dataset version, missing
scenes), expert collection into finevln's layout (with a stand-in env), the CLI's errors."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest

from finevln.cli import main
from finevln.core.actions import Action, Observation
from finevln.datasets.reader import open_dataset
from finevln.datasets.vlnce import dataset_version, known_splits, yaw_to_quaternion
from finevln.envs.habitat.collect import CollectSettings, collect, plan, record_path
from finevln.envs.habitat.config import habitat_sim_available
from finevln.envs.habitat.episodes import check_dataset_version, check_scenes, resolve_scene, scene_name


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(gzip.compress(json.dumps(data, ensure_ascii=False).encode()))


def _ep(eid, scan, instruction, start=(0.0, 0.1, 0.0), goal=(3.0, 0.1, -4.0), yaw=0.4):
    return {"episode_id": eid, "trajectory_id": 7, "scene_id": f"mp3d/{scan}/{scan}.glb",
            "start_position": list(start), "start_rotation": yaw_to_quaternion(yaw),
            "goals": [{"position": list(goal), "radius": 3.0}], "instruction": instruction,
            "reference_path": [list(start), [1.5, 0.1, -2.0], list(goal)], "info": {"geodesic_distance": 5.2}}


@pytest.fixture()
def r2r(tmp_path):
    root = tmp_path / "R2R_VLNCE_v1-3_preprocessed"
    eps = [_ep(str(i), scan, {"instruction_text": f"walk to the sofa {i}", "instruction_tokens": [1, 2]})
           for i, scan in enumerate(["zsNo4HB9uLZ", "zsNo4HB9uLZ", "QUCTc6BB5sX"])]
    _write(root / "val_unseen" / "val_unseen.json.gz", {"episodes": eps, "instruction_vocab": {"word_list": ["<PAD>"]}})
    _write(root / "val_unseen" / "val_unseen_gt.json.gz",
           {"0": {"locations": [[0.0, 0.1, 0.0], [0.25, 0.1, 0.0], [3.0, 0.1, -4.0]], "actions": [1, 1, 0]}})
    return root


@pytest.fixture()
def rxr(tmp_path):
    root = tmp_path / "RxR_VLNCE_v0"
    texts = {"en-US": "Turn around and walk past the table.", "hi-IN": "पीछे मुड़ें और मेज़ के पास से चलें।",
             "te-IN": "వెనక్కి తిరిగి బల్ల దాటి నడవండి."}
    for role in ("guide", "follower"):
        eps = [_ep(f"{role}{i}", "zsNo4HB9uLZ", {"instruction_text": t, "language": lang, "instruction_id": str(i),
                                                 "annotator_id": "a1", "edit_distance": 0.1,
                                                 "timed_instruction": [{"word": "x", "start_time": 0.0}]})
               for i, (lang, t) in enumerate(texts.items())]
        _write(root / "val_unseen" / f"val_unseen_{role}.json.gz", {"episodes": eps})
        _write(root / "val_unseen" / f"val_unseen_{role}_gt.json.gz", {})
    return root, texts


def test_r2r_ce_episodes_in_vlnce_layout(r2r):
    ds = open_dataset(r2r, "val_unseen")
    assert len(ds) == 3 and known_splits(r2r) == ["val_unseen"]
    e0 = ds.episode("0")
    assert e0.scene_id == "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb" and scene_name(e0.scene_id) == "zsNo4HB9uLZ"
    assert abs(e0.start_yaw - 0.4) < 1e-9 and e0.goal_radius == 3.0 and e0.geodesic_distance == 5.2
    assert len(e0.reference_path) == 3 and e0.reference_path[1] == (0.25, 0.1, 0.0)  # the gt locations (nDTW)
    assert ds.episode("1").reference_path[1] == (1.5, 0.1, -2.0) and e0.language == ""
    assert dataset_version(r2r / "val_unseen") == ("R2R_VLNCE", "v1-3")


def test_rxr_ce_role_files_and_multilingual_text(rxr):
    root, texts = rxr
    assert known_splits(root) == ["val_unseen_follower", "val_unseen_guide"]
    ds = open_dataset(root, "val_unseen_guide")
    assert [e.episode_id for e in ds.episodes] == ["guide0", "guide1", "guide2"]
    by_lang = {e.language: e.instruction for e in ds.episodes}
    assert by_lang == texts  # Hindi and Telugu unchanged
    assert open_dataset(root, "val_unseen_follower").episode("follower1").language == "hi-IN"


def test_unknown_split_and_role(rxr, r2r):
    root, _ = rxr
    with pytest.raises(FileNotFoundError, match="unknown RxR role 'leader'.*guide, follower.*found for val_unseen: follower, guide"):
        open_dataset(root, "val_unseen_leader")
    with pytest.raises(FileNotFoundError, match="one file per role; name it val_unseen_<role> .*val_unseen_guide"):
        open_dataset(root, "val_unseen")
    with pytest.raises(FileNotFoundError, match="no split 'test'.*splits found: val_unseen"):
        open_dataset(r2r, "test")


def test_dataset_version_mismatch(tmp_path, r2r, rxr):
    check_dataset_version(r2r, "R2R_VLNCE_v1-3", "val_unseen")
    old = tmp_path / "R2R_VLNCE_v1-2_preprocessed"
    r2r.rename(old)
    with pytest.raises(ValueError, match="episodes are R2R_VLNCE_v1-2, this task expects R2R_VLNCE_v1-3.*dataset_version="):
        check_dataset_version(old, "R2R_VLNCE_v1-3")
    root, _ = rxr
    with pytest.raises(ValueError, match="RxR_VLNCE_v0, this task expects R2R_VLNCE_v1-3.*--task rxr"):
        check_dataset_version(root, "R2R_VLNCE_v1-3")
    check_dataset_version(root, "RxR_VLNCE_v0", "val_unseen_guide")
    plain = tmp_path / "episodes_copy"
    root.rename(plain)  # no version in the path: the content still tells R2R from RxR
    with pytest.raises(ValueError, match="RxR-CE episodes .* given to the R2R-CE task; use --task rxr"):
        check_dataset_version(plain, "R2R_VLNCE_v1-3", "val_unseen_guide")


def test_missing_scenes_are_named_listed_and_counted(tmp_path, r2r):
    scenes = tmp_path / "scene_datasets"
    glb = scenes / "mp3d" / "zsNo4HB9uLZ" / "zsNo4HB9uLZ.glb"
    glb.parent.mkdir(parents=True)
    glb.write_bytes(b"")
    assert resolve_scene(scenes, "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb") == glb
    assert resolve_scene(scenes, "data/scene_datasets/mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb") == glb
    assert resolve_scene(scenes / "mp3d", "mp3d/zsNo4HB9uLZ/zsNo4HB9uLZ.glb") == glb  # DIR = mp3d/ itself
    with pytest.raises(FileNotFoundError, match=r"scene 'mp3d/QUCTc6BB5sX/QUCTc6BB5sX.glb': scene file .*scene_datasets/mp3d/QUCTc6BB5sX/QUCTc6BB5sX.glb does not exist"):
        resolve_scene(scenes, "mp3d/QUCTc6BB5sX/QUCTc6BB5sX.glb")
    eps = open_dataset(r2r, "val_unseen").episodes
    with pytest.raises(FileNotFoundError, match=r"1 of 3 episodes reference 1 scene\(s\) not under .*: mp3d/QUCTc6BB5sX/QUCTc6BB5sX.glb \(1 episodes\)"):
        check_scenes(eps, scenes)
    with pytest.raises(FileNotFoundError, match="scenes directory .* does not exist"):
        check_scenes(eps, tmp_path / "nowhere")
    (scenes / "mp3d" / "QUCTc6BB5sX").mkdir()
    (scenes / "mp3d" / "QUCTc6BB5sX" / "QUCTc6BB5sX.glb").write_bytes(b"")
    check_scenes(eps, scenes)


class PlaneEnv:
    """A stand-in for HabitatNavEnv on an empty floor: the expert turns towards the goal, then
    walks; two named categories, the 'sofa' visible when facing -z."""

    def __init__(self, turn_deg=15.0):
        self.turn = math.radians(turn_deg)
        self.closed = False

    def reset(self, episode):
        self.ep = episode
        self.pos = np.asarray(episode.start_position, dtype=np.float64)
        self.yaw = episode.start_yaw
        self.t = 0
        return self._obs()

    def _obs(self):
        sofa = math.cos(self.yaw - math.pi / 2) > 0.5
        boxes = np.array([[0, 0, 0, 0], [2, 2, 6, 6] if sofa else [0, 0, 0, 0]], np.float32)
        pose = np.eye(4)
        pose[:3, 3] = self.pos + [0, 1.25, 0]
        return Observation(rgb=np.full((8, 8, 3), self.t % 255, np.uint8), depth=np.full((8, 8), 2.0, np.float32),
                           pose=pose, intrinsics=np.eye(3), position=self.pos.copy(), yaw=self.yaw, boxes=boxes,
                           visible=np.array([False, sofa]), entity_ids=np.array([0, 1]), step=self.t)

    def step(self, a):
        if a == Action.MOVE_FORWARD:
            self.pos = self.pos + 0.25 * np.array([math.cos(self.yaw), 0, -math.sin(self.yaw)])
        elif a == Action.TURN_LEFT:
            self.yaw += self.turn
        elif a == Action.TURN_RIGHT:
            self.yaw -= self.turn
        self.t += 1
        return self._obs()

    def expert_action(self):
        d = np.asarray(self.ep.goal_position) - self.pos
        if math.hypot(d[0], d[2]) < 0.5:
            return int(Action.STOP)
        err = math.remainder(math.atan2(-d[2], d[0]) - self.yaw, 2 * math.pi)
        if abs(err) > self.turn / 2:
            return int(Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT)
        return int(Action.MOVE_FORWARD)

    def geodesic_distance(self, position=None):
        p = self.pos if position is None else np.asarray(position)
        return float(np.linalg.norm(np.asarray(self.ep.goal_position)[[0, 2]] - p[[0, 2]]))

    def entity_names(self):
        return {0: "chair", 1: "sofa"}

    def close(self):
        self.closed = True


def test_collect_writes_what_the_reader_reads_sharded_and_resumable(tmp_path, r2r):
    out = tmp_path / "collected"
    made = []

    def factory():
        made.append(PlaneEnv())
        return made[-1]

    settings = CollectSettings(rgb_format="png")
    s1 = collect(r2r, "val_unseen", out, factory, settings, rank=1, world_size=2, progress=False)
    assert s1["collected_now"] == 2 and not s1["merged"]  # rank 1 owns zsNo4HB9uLZ (2 episodes); QUCT is rank 0's
    with pytest.raises(FileNotFoundError):
        open_dataset(out, "val_unseen")
    s0 = collect(r2r, "val_unseen", out, factory, settings, rank=0, world_size=2, progress=False)
    assert s0["collected_now"] == 1 and s0["merged"] and s0["collected"] == 3 and s0["scenes"] == 2
    assert all(e.closed for e in made)
    again = collect(r2r, "val_unseen", out, factory, settings, rank=0, world_size=1, progress=False)
    assert again["collected_now"] == 0 and again["merged"] and len(made) == 2  # nothing redone, no env built
    ds = open_dataset(out, "val_unseen")
    assert sorted(e.episode_id for e in ds.episodes) == ["0", "1", "2"]
    demo = ds.demonstration("1")
    assert demo.actions[-1] == Action.STOP and demo.num_frames == len(demo.actions)
    assert demo.entity_names == ("chair", "sofa") and demo.boxes.shape == (demo.num_frames, 2, 4)
    assert demo.rgb.shape == (demo.num_frames, 8, 8, 3) and demo.depth.shape == (demo.num_frames, 8, 8)
    np.testing.assert_allclose(demo.depth, 2.0)
    assert demo.positions[-1] == pytest.approx(demo.positions[-1])
    assert np.linalg.norm(demo.positions[-1][[0, 2]] - np.array([3.0, -4.0])) < 0.5
    assert (out / "trajectories" / "val_unseen" / "zsNo4HB9uLZ" / "meta" / "info.json").exists()
    indices = {(s, i) for _, s, i in plan(ds.episodes)}
    assert indices == {("QUCTc6BB5sX", 0), ("zsNo4HB9uLZ", 0), ("zsNo4HB9uLZ", 1)}
    assert record_path(out, "val_unseen", "zsNo4HB9uLZ", 1).exists()


def test_collect_counts_an_expert_that_stops_far(tmp_path, r2r):
    class Lazy(PlaneEnv):
        def expert_action(self):
            return int(Action.STOP)

    s = collect(r2r, "val_unseen", tmp_path / "o", Lazy, CollectSettings(), progress=False)
    assert s["collected"] == 0 and s["failed"] == {"stopped_far_from_goal": 3}


def test_cli_errors_without_simulator_or_data(tmp_path, r2r, capsys):
    scenes = tmp_path / "scene_datasets"
    scenes.mkdir()
    rc = main(["eval", "--expert", "--env", "habitat", "--scenes", str(scenes), "--episodes", str(r2r)])
    assert rc == 2 and "collect" in capsys.readouterr().err
    rc = main(["collect", "--env", "habitat", "--episodes", str(r2r), "--split", "val_unseen", "--out", str(tmp_path / "o")])
    assert rc == 2 and "needs --scenes DIR and --episodes DIR" in capsys.readouterr().err
    rc = main(["collect", "--env", "habitat", "--scenes", str(scenes), "--episodes", str(r2r), "--split", "val_unseen",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "3 of 3 episodes reference 2 scene(s) not under" in err
    rc = main(["collect", "--env", "habitat", "--scenes", str(scenes), "--episodes", str(r2r), "--split", "test",
               "--out", str(tmp_path / "o")])
    assert rc == 2 and "no split 'test'" in capsys.readouterr().err
    rc = main(["collect", "--env", "miniworld", "--out", str(tmp_path / "o")])
    assert rc == 2 and "finevln generate" in capsys.readouterr().err
    for scan in ("zsNo4HB9uLZ", "QUCTc6BB5sX"):
        (scenes / "mp3d" / scan).mkdir(parents=True)
        (scenes / "mp3d" / scan / f"{scan}.glb").write_bytes(b"")
    rc = main(["collect", "--env", "habitat", "--scenes", str(scenes), "--episodes", str(r2r), "--split", "val_unseen",
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    if not habitat_sim_available():
        assert rc == 2 and "conda install habitat-sim" in err
