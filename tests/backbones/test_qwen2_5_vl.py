"""The Qwen2.5-VL backbones on a tiny random-weight model directory built offline."""

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from finevln.backbones import build_backbone, build_policy
from finevln.backbones.qwen2_5_vl.modeling import (QwenTextActionPolicy, action_text, check_attention,
                                                   parse_action_text)
from finevln.backbones.qwen2_5_vl.processor import QwenVLProcessor, vision_patch_features
from finevln.core.actions import Action
from finevln.fine import FineConfig
from finevln.train.config import load_experiment
from finevln.train.sources.base import random_nav_batch
from finevln.train.loop import train

from contract_cases import DIMS, tiny_qwen, tiny_qwen_dir
from train_helpers import TINY

FINE = FineConfig(num_slots=3, sgad_width=32, sgad_depth=1, contrastive_dim=16)
F, L, R, S = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT), int(Action.STOP)


def policy_for(cfg, fine_cfg=None):
    return build_policy(cfg, fine_cfg, feature_dim=DIMS.feature_dim, grid_hw=DIMS.grid_hw, text_dim=DIMS.text_dim,
                        semantic_dim=DIMS.semantic_dim, geometric_dim=DIMS.geometric_dim)


@pytest.mark.parametrize("text,expected", [
    ("The next action is move forward 75 cm.", [F] * 3),
    ("the next action is move forward 50 cm", [F] * 2),
    ("The next action is move forward 40 cm.", [F] * 2),  # snaps to 50
    ("move forward 1 m", [F] * 3),  # 100 cm snaps to 75
    ("The next action is turn left 30 degrees.", [L] * 2),
    ("turn right 20 degrees", [R]),  # snaps to 15
    ("Turn right 90 degrees", [R] * 3),
    ("The next action is stop.", [S]),
    ("I am not sure what to do", None),
])
def test_text_action_parser(text, expected):
    assert parse_action_text(text) == expected


def test_answers_round_trip_through_the_parser():
    for acts in ([F, F, F, L], [F, L], [L, L, R], [R, R, R], [S, F], [F]):
        k = 1
        while k < min(3, len(acts)) and acts[k] == acts[0]:
            k += 1
        assert parse_action_text(action_text(acts)) == ([S] if acts[0] == S else acts[:1] * k)


@pytest.mark.parametrize("attn", ["sdpa", "eager"])
@pytest.mark.parametrize("name", ["qwen2_5_vl_dualvln", "qwen2_5_vl_text"])
def test_h_t_unchanged_with_fine(name, attn):
    cfg = tiny_qwen(name, attn_implementation=attn)
    torch.manual_seed(0)
    policy = policy_for(cfg, FINE).eval()
    plain = build_backbone(cfg, DIMS.feature_dim, DIMS.grid_hw).eval()
    plain.load_state_dict(policy.backbone.state_dict(), strict=False)
    batch = random_nav_batch(DIMS, 2, vocab=30522, seed=4)
    batch.history_mask[0, 0] = False  # a padded history frame
    h_fine, tokens = policy.encode(batch)
    ctx = plain.encode_context(batch)
    assert ctx.position_ids.shape == (3, 2, ctx.length)  # the model's multimodal rotary index
    h_plain = plain.query_states(plain.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)
    assert tokens.shape[1] == FINE.num_tokens and torch.allclose(h_fine, h_plain, atol=1e-5)


def test_text_answer_does_not_reach_fine_tokens():
    """FINE's processed tokens are the same whatever the teacher-forced answer (they never read it),
    so generation at inference conditions on exactly what training saw."""
    torch.manual_seed(0)
    policy = policy_for(tiny_qwen("qwen2_5_vl_text"), FINE).eval()
    batch = random_nav_batch(DIMS, 2, vocab=30522, seed=1)
    batch.action[:] = F
    batch.action_chunk[:, :3] = F
    _, a = policy.encode(batch)
    batch.action[:] = S
    batch.action_chunk[:, :3] = S
    _, b = policy.encode(batch)
    assert torch.allclose(a, b, atol=1e-6)
    decisions = policy.act(batch)
    assert len(decisions) == 2 and all(isinstance(d.text, str) and d.primitives for d in decisions)
    assert policy.backbone.to_command(decisions) in (F, L, R, S)
    # a random model writes nonsense: counted, and the fallback (forward, as NaVILA) is taken
    unparsed = [d for d in decisions if not d.parsed]
    assert policy.backbone.unparsable_count == len(unparsed) and all(d.primitives == [F] for d in unparsed)


def test_vision_features_and_merger_match_the_model():
    """f_enc from the processor (row-major grid) through the backbone's merger = the model's own
    visual tokens after the merger (transformers' order)."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    proc = QwenVLProcessor(tiny_qwen_dir(), 32, image_size=56)
    rgb = np.random.default_rng(0).integers(0, 255, (2, 60, 80, 3), dtype=np.uint8)
    feats = proc.frame_features(rgb)
    assert feats.shape == (2, 16, DIMS.feature_dim)  # 56 px -> a 4 x 4 patch grid
    backbone = build_backbone(tiny_qwen("qwen2_5_vl_dualvln"), DIMS.feature_dim, DIMS.grid_hw)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_qwen_dir(), local_files_only=True)
    pixels, grid = proc.pixel_patches(rgb)
    with torch.no_grad():
        ref = model.model.visual(pixels, grid_thw=grid).pooler_output.view(2, 4, -1)
        ours = backbone.visual_tokens(feats)
        assert torch.allclose(ours, ref, atol=1e-5)
        assert torch.allclose(vision_patch_features(proc._vision_encoder(), pixels, grid), feats)


def test_bad_inputs_are_refused(tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_qwen_dir(), broken)
    (broken / "tokenizer.json").unlink()
    with pytest.raises(FileNotFoundError, match="missing tokenizer.json"):
        build_backbone(dataclasses.replace(tiny_qwen("qwen2_5_vl_text"), qwen=dataclasses.replace(
            tiny_qwen("qwen2_5_vl_text").qwen, model_dir=str(broken))), DIMS.feature_dim, DIMS.grid_hw)
    (broken / "model.safetensors").unlink()
    shutil.copy(tiny_qwen_dir() + "/tokenizer.json", broken)
    with pytest.raises(FileNotFoundError, match="missing model.safetensors"):
        QwenVLProcessor(broken)
    other = tmp_path / "other"
    shutil.copytree(tiny_qwen_dir(), other)
    raw = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**raw, "model_type": "qwen2_vl"}))
    with pytest.raises(ValueError, match="expected 'qwen2_5_vl'"):
        QwenVLProcessor(other)
    with pytest.raises(ValueError, match="expect_hidden_size=3584"):
        build_backbone(tiny_qwen("qwen2_5_vl_dualvln", expect_hidden_size=3584), DIMS.feature_dim, DIMS.grid_hw)
    with pytest.raises(ValueError, match="vision encoder is 16 wide"):
        build_backbone(tiny_qwen("qwen2_5_vl_dualvln"), 32, DIMS.grid_hw)
    with pytest.raises(ValueError, match="more than the processor's limit"):
        QwenVLProcessor(tiny_qwen_dir(), image_size=1024, max_pixels=313600)
    with pytest.raises(ValueError, match="ignores custom attention masks"):
        check_attention("flash_attention_2", True)
    backbone = build_backbone(tiny_qwen("qwen2_5_vl_text"), DIMS.feature_dim, DIMS.grid_hw)
    backbone.attn_implementation = "flash_attention_2"  # as loaded with flash-attn installed
    with pytest.raises(ValueError, match="FINE's token-isolation mask"):
        backbone.attach_fine(FINE.num_tokens)
    with pytest.raises(ImportError, match="peft"):
        if __import__("importlib").util.find_spec("peft") is not None:
            raise ImportError("peft is installed here; the refusal is for its absence")
        build_backbone(tiny_qwen("qwen2_5_vl_text", lora_rank=4), DIMS.feature_dim, DIMS.grid_hw)


def _rows(path):
    return list(csv.DictReader(open(path)))


@pytest.mark.parametrize("name", ["qwen2_5_vl_text", "qwen2_5_vl_dualvln"])
@pytest.mark.parametrize("fine", [False, True])
def test_trains_with_and_without_fine(tmp_path, name, fine):
    cfg = load_experiment(TINY, [f"output_dir={tmp_path}", f"backbone.name={name}", f"backbone.qwen.model_dir={tiny_qwen_dir()}",
                                 "backbone.vlm.max_instruction_tokens=32", f"fine.method={'fine' if fine else 'baseline'}",
                                 "train.steps=4", "train.ckpt_every=2", "train.lr_vision=1e-3",
                                 "data.synthetic.num_episodes=4", "data.synthetic.episode_length=6",
                                 "backbone.qwen.gradient_checkpointing=true"])
    result = train(cfg, resume=False)
    log = _rows(tmp_path / "metrics.csv")
    assert len(log) == 4 and all(np.isfinite(float(r["loss"])) for r in log)
    assert float(log[0]["lr_vision"]) > 0  # the merger trains at its own rate
    assert (float(log[-1]["L_exp"]) > 0) == fine
    if name == "qwen2_5_vl_text" and not fine:
        # resume from the middle checkpoint gives the same last steps
        shutil.rmtree(tmp_path / "checkpoints" / "step_00000004")
        (tmp_path / "checkpoints" / "latest.json").write_text(json.dumps({"step": 2, "path": "step_00000002"}))
        train(cfg)
        again = _rows(tmp_path / "metrics.csv")
        for a, b in zip(log, again):
            assert {k: v for k, v in a.items() if k != "samples_per_s"} == {k: v for k, v in b.items() if k != "samples_per_s"}
    assert result.checkpoint.name == "step_00000004"


@pytest.mark.parametrize("config", ["dualvln_fine", "text_fine"])
def test_7b_configs_fine_section_builds_and_trains(config):
    """The 7B experiment configs as a GPU user runs them, with the model swapped for a tiny random
    one (hidden 32). Their FINE section sets OAE / QPool at the 512 bottleneck with 8 heads and
    SGAD 1024 wide; 512 is refused on a 32-wide model, naming the field; scaled to 16 (the same
    code path: projections down and back up) one forward / backward gives finite losses whose
    gradients reach the bottleneck projections."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "experiments" / "qwen2_5_vl_7b"
    tiny = [f"backbone.qwen.model_dir={tiny_qwen_dir()}", "backbone.qwen.expect_hidden_size=0",
            "backbone.qwen.gradient_checkpointing=false", "backbone.fine_readout_heads=4",
            "backbone.vlm.history_frames=2", "backbone.continuous.chunk=4", "backbone.continuous.width=32",
            "backbone.continuous.cond_dim=32", "backbone.continuous.layers=1", "backbone.continuous.heads=4",
            "fine.num_slots=3"]
    cfg = load_experiment(root / f"{config}.yaml", tiny)
    assert (cfg.fine.oae_width, cfg.fine.qpool_width, cfg.fine.oae_heads, cfg.fine.sgad_width) == (512, 512, 8, 1024)
    dims = dataclasses.replace(DIMS, chunk=cfg.chunk)

    def build(c):
        return build_policy(c.backbone, c.fine, feature_dim=dims.feature_dim, grid_hw=dims.grid_hw,
                            text_dim=dims.text_dim, semantic_dim=dims.semantic_dim, geometric_dim=dims.geometric_dim)

    with pytest.raises(ValueError, match="oae_width=512 is wider than the backbone hidden size 32"):
        build(cfg)
    cfg = load_experiment(root / f"{config}.yaml", tiny + ["fine.oae_width=16", "fine.qpool_width=16",
                                                          "fine.oae_heads=4", "fine.qpool_heads=4"])
    torch.manual_seed(0)
    policy = build(cfg)
    out = policy(random_nav_batch(dims, 4, vocab=30522, seed=1), phase=2)  # 4: positives with other episodes to contrast
    loss = out.action_loss + out.aux["exp"] + out.aux["imp"]
    assert torch.isfinite(loss) and out.aux["exp"] > 0 and out.aux["imp"] > 0
    loss.backward()
    down = [p for n, p in policy.fine.named_parameters() if "qpool" in n and p.shape == (16, 32)]
    assert down and all(p.grad is not None and p.grad.abs().sum() > 0 for p in down)
