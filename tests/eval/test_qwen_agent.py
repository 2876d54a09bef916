"""A Qwen2.5-VL policy is run on its own processor's frame features: the model directory's frozen
vision encoder (``backbone.qwen``), never the embedded vision tower, in the agent (eval), in an
export (which records the model directory instead of copying it) and in the in-memory
demonstration source. A tiny random Qwen2.5-VL (16-wide f_enc) trains 2 steps on a store of one
toy episode; the data root also holds an embedded tower 32 wide, which must never be read."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from finevln.backbones.qwen2_5_vl.processor import QwenVLProcessor
from finevln.cli import main
from finevln.train.config import load_experiment
from finevln.train.loop import train

from contract_cases import tiny_qwen_dir
from prep_helpers import ENTITIES, ToyEnv, make_episode, write_toy_interndata
from train_helpers import TINY

TOWER_WIDTH = 32  # the embedded tower in the data root; the tiny Qwen's f_enc is 16 wide


class ToyNavEnv(ToyEnv):
    """The toy env with what the evaluator's rollout reads: distance to the goal, entity names, and
    ``move`` for the DualVLN head's waypoint commands."""

    def geodesic_distance(self) -> float:
        return float(math.hypot(self.x + 4.0, self.z + 2.5))

    def entity_names(self) -> dict[int, str]:
        return {e[0]: e[1] for e in ENTITIES}

    def move(self, forward_m: float, turn_rad: float):
        self.yaw += turn_rad
        self.x += forward_m * math.cos(self.yaw)
        self.z -= forward_m * math.sin(self.yaw)
        self.steps += 1
        return self._obs()


def run_config(root, data, *extra):
    return load_experiment(TINY, [f"output_dir={root / 'run'}", "backbone.name=qwen2_5_vl_dualvln",
                                  f"backbone.qwen.model_dir={tiny_qwen_dir()}", "backbone.qwen.image_size=56",
                                  "backbone.vlm.max_instruction_tokens=32", f"data.root={data}", "data.budget=",
                                  "data.val_split=", "train.batch_size=4", "fine.method=fine", *extra])


@pytest.fixture(scope="module")
def qwen_run(tmp_path_factory):
    """(data root, run dir) of qwen2_5_vl_dualvln + FINE trained 2 steps on a Qwen store."""
    from finevln.encoders.vision.pretrain import save_tower
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("qwen_eval")
    data = write_toy_interndata(root / "data", episodes=[make_episode("ep0")])
    torch.manual_seed(0)
    tower = VisionTower(VisionTowerConfig(image_size=32, grid=8, width=TOWER_WIDTH, depth=1, heads=2,
                                          stem_channels=(4, 8)))
    save_tower(tower.eval(), data / "vision_tower", {"data_hash": "random-test-tower"})  # the trap
    assert main(["prepare", "--data", str(data), "--out", str(root / "store"), "--split", "train",
                 "--processor", "qwen2_5_vl", "--model-dir", tiny_qwen_dir(), "--world-model", "none", "--no-progress",
                 "--set", "qwen.image_size=56", "--set", "targets.grid_hw=[4,4]"]) == 0
    train(run_config(root, data, "data.source=store", f"data.store={root / 'store'}", "train.steps=2"), resume=False)
    return data, root / "run"


@pytest.fixture
def no_tower(monkeypatch):
    """Any load of an embedded vision tower fails the test."""
    import finevln.encoders.vision.tower as tower_module

    def refuse(*args, **kwargs):
        raise AssertionError(f"the embedded vision tower was loaded ({args})")

    monkeypatch.setattr(tower_module, "load_vision_tower", refuse)


def toy_observation():
    return ToyNavEnv().reset(make_episode("ep0"))


def test_the_agent_computes_frames_with_the_qwen_processor(qwen_run, no_tower):
    from finevln.eval.agent import PolicyAgent
    from finevln.eval.evaluator import rollout

    data, run = qwen_run
    meta = json.loads(next((run / "checkpoints").glob("step_*/meta.json")).read_text())
    assert meta["frame_encoder"]["processor"] == "qwen2_5_vl" and meta["frame_encoder"]["f_enc"].endswith(":56px")
    agent = PolicyAgent.from_checkpoint(run)  # no_tower: the embedded tower is never loaded
    assert agent.tower is None and isinstance(agent.processor, QwenVLProcessor)
    vision_width = json.loads(open(f"{tiny_qwen_dir()}/config.json").read())["vision_config"]["hidden_size"]
    obs = toy_observation()
    agent.reset(make_episode("ep0"))
    agent.set_scene_entities(ToyNavEnv().entity_names())
    feats = agent.observe_batch(obs).current_features
    assert feats.shape == (1, 16, vision_width) and vision_width == 16 != TOWER_WIDTH
    want = QwenVLProcessor(tiny_qwen_dir(), 32, image_size=56).frame_features(obs.rgb[None])
    torch.testing.assert_close(feats, want)
    # the evaluator's own rollout, through the DualVLN head's waypoint commands
    result = rollout(ToyNavEnv(), agent, make_episode("ep0"), max_steps=2)
    assert 1 <= result["steps"] <= 2 and np.isfinite(result["distances"]).all()


def test_a_tower_or_another_f_enc_is_refused(qwen_run, tmp_path):
    from safetensors.torch import load_file, save_file

    from finevln.core.batch import DataDims
    from finevln.eval.agent import PolicyAgent, check_checkpoint, check_frame_features

    data, run = qwen_run
    with pytest.raises(ValueError, match="reads no vision tower"):
        PolicyAgent.from_checkpoint(run, tower_dir=data / "vision_tower")
    dims = DataDims(**{**json.loads(next((run / "checkpoints").glob("step_*/meta.json")).read_text())["dims"],
                       "grid_hw": (4, 4)})
    with pytest.raises(ValueError, match=r"trained on frame features of \(4, 4\) patches of width 16, but processor "
                                         r"'qwen2_5_vl' gives \(8, 8\) patches of width 16 \(the vision encoder of .* at 112 px"):
        check_frame_features(QwenVLProcessor(tiny_qwen_dir(), 32, image_size=112), dims, str(run))
    # a model directory of the same sizes but other vision weights (--model-dir): refused by identity
    other = tmp_path / "other_model"
    shutil.copytree(tiny_qwen_dir(), other)
    state = load_file(str(other / "model.safetensors"))
    name = next(k for k in state if "visual.blocks." in k)
    state[name] = state[name] + 0.01
    save_file(state, str(other / "model.safetensors"), metadata={"format": "pt"})
    refused = r"trained on frame features qwen2_5_vl-vision@\w+:56px, but the vision encoder of .*other_model.* gives"
    with pytest.raises(ValueError, match=refused):
        PolicyAgent.from_checkpoint(run, model_dir=other)
    with pytest.raises(ValueError, match=refused):  # what eval runs once before its workers start
        check_checkpoint(run, model_dir=other)
    check_checkpoint(run)


def test_an_export_records_the_model_dir_and_needs_it(qwen_run, tmp_path, no_tower, capsys):
    from finevln.eval.agent import PolicyAgent
    from finevln.serve.export import export_policy
    from finevln.serve.service import PolicyService

    data, run = qwen_run
    model = tmp_path / "model"  # where the model directory is while exporting
    shutil.copytree(tiny_qwen_dir(), model)
    out = export_policy(run, tmp_path / "export", model_dir=model)
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert names == {"manifest.json", "model.safetensors", "config.json", "meta.json", "policy.json", "parses.jsonl",
                     "statistics.json", "README.md"}  # no vision_tower/, nothing of the model directory
    served = json.loads((out / "policy.json").read_text())
    need = served["frame_encoder"]
    assert need["model_dir"] == str(model) and need["f_enc"].endswith(":56px") and need["grid_hw"] == [4, 4]
    assert served["vision_tower"] is None
    assert json.loads((out / "manifest.json").read_text())["requires"]["model_dir"]["f_enc"] == need["f_enc"]
    assert "--model-dir" in (out / "README.md").read_text()

    moved = tmp_path / "robot_model"  # the robot has the directory elsewhere
    model.rename(moved)
    for load in (lambda: PolicyAgent.from_checkpoint(out), lambda: PolicyService(out)):
        with pytest.raises(FileNotFoundError, match=r"model_dir=.*model' is not a directory on this machine: pass "
                                                    r"--model-dir DIR"):
            load()
    assert main(["serve", str(out)]) == 2 and "pass --model-dir DIR" in capsys.readouterr().err
    exported = PolicyAgent.from_checkpoint(out, model_dir=moved)
    checkpoint = PolicyAgent.from_checkpoint(run)
    assert exported.tower is None and str(exported.processor.model_dir) == str(moved)
    episode = make_episode("ep0")
    for agent in (exported, checkpoint):
        agent.reset(episode)
        agent.set_scene_entities(ToyNavEnv().entity_names())
    obs = toy_observation()
    ba, bb = exported.observe_batch(obs), checkpoint.observe_batch(obs)
    torch.testing.assert_close(ba.current_features, bb.current_features)
    with torch.no_grad():
        torch.testing.assert_close(exported.policy.encode(ba)[0], checkpoint.policy.encode(bb)[0])
    assert PolicyService(out, model_dir=moved).agent.tower is None


def test_the_demonstration_source_uses_the_qwen_processor(qwen_run, no_tower):
    from finevln.datasets.reader import open_dataset
    from finevln.train.sources import build_datasets

    data, run = qwen_run
    train_set, _ = build_datasets(run_config(run.parent / "demos", data, "data.source=demonstrations",
                                             "fine.method=baseline"))
    assert train_set.dims.feature_dim == 16 != TOWER_WIDTH and train_set.dims.grid_hw == (4, 4)
    assert train_set.frame_encoder["processor"] == "qwen2_5_vl"
    source = open_dataset(data, "train")
    rgb = source.demonstration(source.episodes[0].episode_id).rgb[:1]
    want = QwenVLProcessor(tiny_qwen_dir(), 32, image_size=56).frame_features(rgb)
    torch.testing.assert_close(train_set[0]["current_features"], want[0], rtol=2e-3, atol=2e-3)  # float16


def test_the_demonstration_source_still_reads_the_tower_for_an_embedded_backbone(qwen_run):
    from finevln.train.sources import build_datasets

    data, run = qwen_run
    train_set, _ = build_datasets(run_config(run.parent / "demos_embedded", data, "data.source=demonstrations",
                                             "fine.method=baseline", "backbone.name=discrete"))
    assert train_set.dims.feature_dim == TOWER_WIDTH and train_set.dims.grid_hw == (8, 8)
    assert train_set.frame_encoder["processor"] == "embedded"
    assert train_set.frame_encoder["f_enc"].startswith("vision-tower@random-test-tower")
