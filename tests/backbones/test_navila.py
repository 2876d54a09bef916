"""The NaVILA backbone on tiny random-weight checkpoints written in VILA's folder layout
(``finevln.backbones.navila.tiny``: a 2-layer Llama, a 2-layer SigLIP, the mlp_downsample projector).

The reference forward below is written straight from NaVILA's VILA code (mateoguaman/NaVILA:
``llava/model/multimodal_projector/base_projector.py`` for the projector,
``llava/model/multimodal_encoder/vision_encoder.py`` for ``hidden_states[select_layer]``,
``llava/mm_utils.py`` for ``tokenizer_image_token``, ``llava/conversation.py`` for ``llama_3`` and
``llava/model/llava_arch.py`` for splicing the image features in), on transformers' own
``SiglipVisionModel`` and ``LlamaForCausalLM`` loaded with ``from_pretrained``."""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import shutil
import tempfile

import numpy as np
import pytest
import torch
from torch import nn

from finevln.backbones import build_backbone, build_policy
from finevln.backbones.navila.loading import checkpoint_configs, load_projector
from finevln.backbones.navila.processor import NavilaProcessor, navila_prompt
from finevln.backbones.navila.tiny import write_tiny_checkpoint
from finevln.core.actions import Action
from finevln.core.batch import DataDims
from finevln.fine import FineConfig
from finevln.train.config import load_experiment
from finevln.train.loop import train
from finevln.train.sources.base import random_nav_batch

from contract_cases import DIMS, tiny_navila, tiny_navila_dir
from train_helpers import TINY

FINE = FineConfig(num_slots=3, sgad_width=32, sgad_depth=1, contrastive_dim=16)
F, L, R, S = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT), int(Action.STOP)


# --- the reference, from VILA's definitions ------------------------------------------------------
class VilaDownSampleBlock(nn.Module):  # base_projector.py, NaVILA's version (no final permute)
    def forward(self, x):
        vit_embeds = x
        h = w = int(vit_embeds.shape[1] ** 0.5)
        vit_embeds = vit_embeds.reshape(vit_embeds.shape[0], h, w, -1)
        vit_embeds = self.flat_square(vit_embeds)
        vit_embeds = vit_embeds.reshape(vit_embeds.shape[0], -1, vit_embeds.shape[-1])
        return vit_embeds

    def flat_square(self, x):
        n, w, h, c = x.size()
        if w % 2 == 1:
            x = torch.concat([x, torch.zeros((n, 1, h, c), dtype=x.dtype).to(x.device)], dim=1).contiguous()
            n, w, h, c = x.size()
        if h % 2 == 1:
            x = torch.concat([x, torch.zeros((n, w, 1, c), dtype=x.dtype).to(x.device)], dim=2).contiguous()
            n, w, h, c = x.size()
        x = x.view(n, w, int(h / 2), int(c * 2))
        x = x.permute(0, 2, 1, 3).contiguous()
        x = x.view(n, int(h / 2), int(w / 2), int(c * 4))
        return x


def vila_mlp_downsample(mm_hidden_size, hidden_size):  # MultimodalProjector, mm_projector_type mlp_downsample
    return nn.Sequential(VilaDownSampleBlock(), nn.LayerNorm(mm_hidden_size * 4),
                         nn.Linear(mm_hidden_size * 4, hidden_size), nn.GELU(), nn.Linear(hidden_size, hidden_size))


def tokenizer_image_token(prompt, tokenizer, image_token_index=-200):  # mm_utils.py
    prompt_chunks = [tokenizer(chunk).input_ids for chunk in prompt.split("<image>")]

    def insert_separator(X, sep):
        return [ele for sublist in zip(X, [sep] * len(X)) for ele in sublist][:-1]

    input_ids = []
    offset = 0
    if len(prompt_chunks) > 0 and len(prompt_chunks[0]) > 0 and prompt_chunks[0][0] == tokenizer.bos_token_id:
        offset = 1
        input_ids.append(prompt_chunks[0][0])
    for x in insert_separator(prompt_chunks, [image_token_index] * (offset + 1)):
        input_ids.extend(x[offset:])
    return input_ids


def llama_3_prompt(question, answer=None):  # conversation.py: llama_3_chat, SeparatorStyle.LLAMA_3
    system = ("<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\nYou are a helpful language and vision "
              "assistant. You are able to understand the visual content that the user provides, and assist the user "
              "with a variety of tasks using natural language.")
    user, assistant = "<|start_header_id|>user<|end_header_id|>\n\n", "<|start_header_id|>assistant<|end_header_id|>\n\n"
    ret = system + "<|eot_id|>" + user + question + "<|eot_id|>" + assistant
    return ret if answer is None else ret + answer + "<|end_of_text|>"  # sep2 ends the last (trained) message


@torch.no_grad()
def vila_reference(model_dir, rgb, instruction, answer):
    """(projected tokens per frame, LM logits) of NaVILA's forward: frames -> SigLIP hidden_states[-2]
    -> mlp_downsample; the llama_3 prompt with len(rgb) - 1 history <image>s and the current one,
    tokenised by tokenizer_image_token; text embeddings with each frame's tokens spliced in at its
    <image> (llava_arch.prepare_inputs_labels_for_multimodal); LlamaForCausalLM over them."""
    from PIL import Image
    from safetensors.torch import load_file
    from transformers import AutoTokenizer, LlamaForCausalLM, SiglipImageProcessorPil, SiglipVisionModel

    top = json.loads(open(f"{model_dir}/config.json").read())
    tower = SiglipVisionModel.from_pretrained(f"{model_dir}/vision_tower", local_files_only=True).eval()
    image_processor = SiglipImageProcessorPil.from_pretrained(f"{model_dir}/vision_tower", local_files_only=True)
    projector = vila_mlp_downsample(top["mm_hidden_size"], top["hidden_size"])
    projector.load_state_dict({k.removeprefix("layers."): v for k, v in
                               load_file(f"{model_dir}/mm_projector/model.safetensors").items()})
    llm = LlamaForCausalLM.from_pretrained(f"{model_dir}/llm", local_files_only=True).eval()
    tok = AutoTokenizer.from_pretrained(f"{model_dir}/llm", local_files_only=True)
    size = image_processor.size["height"]
    images = [Image.fromarray(f).resize((size, size)) for f in rgb]  # image_aspect_ratio: resize
    pixels = image_processor(images=images, return_tensors="pt")["pixel_values"]
    feats = tower(pixels, output_hidden_states=True).hidden_states[top["mm_vision_select_layer"]]  # cls_patch: all
    image_features = projector(feats)
    interleaved_images = "<image>\n" * (len(rgb) - 1)  # navila_trainer.py's question, verbatim
    question = (
        f"Imagine you are a robot programmed for navigation tasks. You have been given a video "
        f'of historical observations {interleaved_images}, and current observation <image>\n. Your assigned task is: "{instruction}" '
        f"Analyze this series of images to decide your next action, which could be turning left or right by a specific "
        f"degree, moving forward a certain distance, or stop if the task is completed."
    )
    ids = torch.tensor(tokenizer_image_token(llama_3_prompt(question, answer), tok))
    embeds = llm.model.embed_tokens(ids.clamp(min=0))
    pieces, k, start = [], 0, 0
    for i in torch.where(ids == -200)[0].tolist():
        pieces += [embeds[start:i], image_features[k]]
        k, start = k + 1, i + 1
    pieces.append(embeds[start:])
    sequence = torch.cat(pieces)[None]
    logits = llm(inputs_embeds=sequence, position_ids=torch.arange(sequence.shape[1])[None]).logits[0]
    return image_features, logits, feats


@functools.lru_cache(maxsize=1)
def odd_grid_dir() -> str:
    """A tiny checkpoint at 70 px: a 5 x 5 patch grid, padded to 6 x 6 by mlp_downsample (as 27 -> 28)."""
    path = tempfile.mkdtemp(prefix="finevln_tiny_navila_odd_")
    import atexit

    atexit.register(shutil.rmtree, path, True)
    return str(write_tiny_checkpoint(path, vision_width=16, image_size=70, seed=3))


def navila_cfg(model_dir, history=7, **navila):
    from finevln.backbones.config import BackboneConfig, NavilaConfig, VLMConfig

    return BackboneConfig(name="navila", vlm=VLMConfig(history_frames=history, max_instruction_tokens=32),
                          navila=NavilaConfig(model_dir=model_dir, **navila))


def test_the_loader_reads_the_vila_layout():
    configs = checkpoint_configs(tiny_navila_dir())
    assert configs["top"]["model_type"] == "llava_llama" and configs["projector"]["mm_projector_type"] == "mlp_downsample"
    assert (configs["llm"].hidden_size, configs["llm"].num_hidden_layers) == (32, 2)
    assert (configs["vision"].hidden_size, configs["vision"].num_hidden_layers) == (16, 2)
    from safetensors import safe_open

    projector = load_projector(tiny_navila_dir())
    with safe_open(f"{tiny_navila_dir()}/mm_projector/model.safetensors", "pt") as f:
        assert set(f.keys()) == set(projector.state_dict()) == {
            "layers.1.weight", "layers.1.bias", "layers.2.weight", "layers.2.bias", "layers.4.weight", "layers.4.bias"}
    with safe_open(f"{tiny_navila_dir()}/vision_tower/model.safetensors", "pt") as f:
        assert all(k.startswith("vision_model.") for k in f.keys())  # VILA's (transformers 4) weight names
    proc = NavilaProcessor(tiny_navila_dir(), 32)
    assert proc.grid_hw == (4, 4) and proc.feature_dim == 16 and proc.depth == 1  # hidden_states[-2] of 2 layers


@pytest.mark.parametrize("tuned", [0, 1])
def test_forward_equals_the_vila_reference(tuned):
    """8 frames (7 history + current) at an odd patch grid, the teacher-forced answer after the
    prompt: f_enc -> (tuned SigLIP layers) -> projector equals VILA's projected tokens, and the LM's
    logits over the whole sequence equal NaVILA's forward."""
    model_dir = odd_grid_dir()
    rgb = np.random.default_rng(0).integers(0, 255, (8, 48, 64, 3), dtype=np.uint8)
    instruction = "walk past the red sofa and stop at the plant"
    answer_acts = [F, F, L]
    ref_tokens, ref_logits, ref_feats = vila_reference(model_dir, rgb, instruction, "The next action is move forward 50 cm.")
    cfg = navila_cfg(model_dir, tuned_vision_layers=tuned)
    proc = NavilaProcessor(model_dir, 32, tuned_vision_layers=tuned)
    feats = proc.frame_features(rgb)
    assert feats.shape == (8, 25, 16) and proc.grid_hw == (5, 5)
    torch.manual_seed(0)
    backbone = build_backbone(cfg, 16, (5, 5)).eval()
    with torch.no_grad():
        tokens = backbone.visual_tokens(feats)
        assert tokens.shape == (8, 9, 32)  # 5 x 5 -> padded 6 x 6 -> 3 x 3 merged
        assert torch.allclose(tokens, ref_tokens, atol=1e-5)
        if tuned == 0:
            assert torch.allclose(feats, ref_feats, atol=1e-6)  # f_enc = hidden_states[-2]
        dims = DataDims(feature_dim=16, grid_hw=(5, 5), text_dim=16, semantic_dim=16, geometric_dim=4, num_slots=3,
                        history_frames=7, chunk=4, has_fine_targets=False)
        batch = random_nav_batch(dims, 1, seed=0, with_fine=False, vocab=30522)
        ids = proc.instruction_ids(instruction)
        batch.instruction_ids = torch.tensor([ids])
        batch.instruction_mask = torch.ones(1, len(ids), dtype=torch.bool)
        batch.history_features, batch.current_features = feats[None, :7], feats[7:]
        batch.history_mask = torch.ones(1, 7, dtype=torch.bool)
        batch.action[:] = answer_acts[0]
        batch.action_chunk[0, :3] = torch.tensor(answer_acts)
        ctx = backbone.encode_context(batch)
        logits = backbone.lm_head(backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids))[0]
    real = ctx.valid[0]
    assert int(real.sum()) == ref_logits.shape[0]
    assert torch.allclose(logits[real], ref_logits, atol=1e-4)
    assert ctx.position_ids[0, real].tolist() == list(range(ref_logits.shape[0]))


def test_prompt_segments_cut_navilas_prompt():
    """The segments around the frames and the instruction, joined with the image placeholders, are
    tokenizer_image_token of NaVILA's whole prompt (the instruction tokenised apart)."""
    proc = NavilaProcessor(tiny_navila_dir(), 32)
    seg = proc.prompt_segments()
    instruction = "turn left at the kitchen"
    ours = seg["intro"] + ([-200] + seg["between"]) * 6 + [-200] + seg["before_current"] + [-200] + seg["before_task"]
    ours += proc.instruction_ids(instruction) + seg["after_task"]
    assert ours == tokenizer_image_token(navila_prompt(instruction, 7), proc.tokenizer)
    assert navila_prompt(instruction, 7) == llama_3_prompt(navila_prompt(instruction, 7).split("user<|end_header_id|>\n\n")[1]
                                                           .split("<|eot_id|>")[0])
    assert ours[:2] == [proc.tokenizer.bos_token_id] * 2  # the BOS, then the template's literal <|begin_of_text|>


def test_text_actions_train_and_decode_greedily():
    """The answer's targets end with <|end_of_text|>; FINE's tokens never read the answer; greedy
    decoding stops on <|end_of_text|> or <|eot_id|>, and the shared parser snaps and falls back."""
    from finevln.backbones.text_actions import action_text, parse_action_text

    torch.manual_seed(0)
    policy = build_policy(tiny_navila(), FINE, feature_dim=16, grid_hw=(4, 4), text_dim=16, semantic_dim=16,
                          geometric_dim=4).eval()
    backbone = policy.backbone
    tok = backbone.processor_.tokenizer
    assert backbone.stop_ids == [tok.convert_tokens_to_ids("<|end_of_text|>"), tok.convert_tokens_to_ids("<|eot_id|>")]
    batch = random_nav_batch(DIMS, 2, vocab=30522, seed=1)
    batch.action[:] = F
    batch.action_chunk[:, :3] = F
    labels = backbone.answer_labels(batch)
    assert tok.decode([t for t in labels[0].tolist() if t >= 0][:-1]) == action_text([F, F, F]).lower()
    assert labels[0][labels[0] >= 0][-1] == backbone.eos_id
    _, a = policy.encode(batch)
    batch.action[:] = S
    batch.action_chunk[:, :3] = S
    _, b = policy.encode(batch)
    assert torch.allclose(a, b, atol=1e-6)
    decisions = policy.act(batch)
    assert len(decisions) == 2 and all(d.primitives for d in decisions)
    assert backbone.to_command(decisions) in (F, L, R, S)
    unparsed = [d for d in decisions if not d.parsed]
    assert backbone.unparsable_count == len(unparsed) and all(d.primitives == [F] for d in unparsed)
    assert parse_action_text("The next action is turn right 40 degrees.") == [R] * 3  # snaps to 45


def test_parameter_groups_lora_and_fsdp_units():
    """"lm" / "vision" (the tuned SigLIP layer) / "projector"; LoRA leaves only adapters training in
    the decoder stack; the FSDP units are the Llama decoder layers (the SigLIP layer stays in the root)."""
    from finevln.train.fsdp import decoder_layers

    policy = build_policy(tiny_navila(lora_rank=2), FINE, feature_dim=16, grid_hw=(4, 4), text_dim=16,
                          semantic_dim=16, geometric_dim=4)
    groups = policy.backbone.parameter_groups()
    assert groups["vision"] and groups["projector"] and groups["lm"]
    assert all(p.requires_grad for g in groups.values() for p in g)
    named = {id(p): n for n, p in policy.backbone.named_parameters()}
    # the LM's own weights are frozen; lm_head (outside the decoder stack) trains, as on Qwen2.5-VL
    assert all("lora_" in named[id(p)] or named[id(p)].startswith(("fine_readout", "lm_head")) for p in groups["lm"])
    assert any("lora_" in named[id(p)] for p in groups["lm"])
    assert {id(p) for p in groups["vision"]} == {id(p) for p in policy.backbone.vision_layers.parameters()}
    units = decoder_layers(policy)
    assert [type(u).__name__ for u in units] == ["LlamaDecoderLayer"] * 2
    out = policy(random_nav_batch(DIMS, 2, vocab=30522, seed=2))
    out.action_loss.backward()
    assert all(p.grad is not None for p in groups["projector"] + groups["vision"])


def _copy(tmp_path, name="ckpt"):
    out = tmp_path / name
    shutil.copytree(tiny_navila_dir(), out)
    return out


def _edit_json(path, **changes):
    raw = json.loads(path.read_text())
    path.write_text(json.dumps({**raw, **changes}))


REFUSALS = {
    # kind -> (how the copy is broken, the error, the message it names)
    "missing llm/": (lambda p: shutil.rmtree(p / "llm"), FileNotFoundError, r"missing the sub-folder llm/"),
    "missing vision_tower/": (lambda p: shutil.rmtree(p / "vision_tower"), FileNotFoundError,
                              r"missing the sub-folder vision_tower/"),
    "missing mm_projector/": (lambda p: shutil.rmtree(p / "mm_projector"), FileNotFoundError,
                              r"missing the sub-folder mm_projector/"),
    "missing config.json": (lambda p: (p / "config.json").unlink(), FileNotFoundError, r"missing config.json"),
    "missing weights": (lambda p: (p / "mm_projector" / "model.safetensors").unlink(), FileNotFoundError,
                        r"mm_projector: missing model.safetensors"),
    "missing tokenizer": (lambda p: [(p / "llm" / n).unlink() for n in ("tokenizer.json", "tokenizer_config.json")],
                          FileNotFoundError, r"llm: missing tokenizer.json"),
    "another model type": (lambda p: _edit_json(p / "config.json", model_type="qwen2_5_vl"), ValueError,
                           r"model_type='qwen2_5_vl', expected 'llava_llama'"),
    "another language model": (lambda p: _edit_json(p / "llm" / "config.json", model_type="qwen2"), ValueError,
                               r"llm/config.json: model_type='qwen2', expected 'llama'"),
    "another projector": (lambda p: _edit_json(p / "mm_projector" / "config.json", mm_projector_type="mlp2x_gelu"),
                          ValueError, r"mm_projector_type='mlp2x_gelu', expected 'mlp_downsample'"),
    "patch features": (lambda p: _edit_json(p / "config.json", mm_vision_select_feature="patch"), ValueError,
                       r"mm_vision_select_feature='patch', expected 'cls_patch'"),
    "sizes that disagree": (lambda p: _edit_json(p / "config.json", mm_hidden_size=1152), ValueError,
                            r"mm_hidden_size=1152, but the vision tower's width is 16"),
    "projector weights of another size": (lambda p: _wrong_projector(p), ValueError,
                                          r"mm_projector/model.safetensors: does not fit .*size mismatch"),
}


def _wrong_projector(path):
    from safetensors.torch import save_file

    from finevln.backbones.navila.projector import MlpDownsampleProjector

    save_file(MlpDownsampleProjector(16, 48).state_dict(), str(path / "mm_projector" / "model.safetensors"))


@pytest.mark.parametrize("kind", sorted(REFUSALS))
def test_bad_checkpoint_folders_are_refused(tmp_path, kind):
    breaks, error, message = REFUSALS[kind]
    broken = _copy(tmp_path)
    breaks(broken)
    with pytest.raises(error, match=message):
        build_backbone(navila_cfg(str(broken), history=2), 16, (4, 4))


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="model_dir is empty"):
        build_backbone(navila_cfg(""), 16, (4, 4))
    with pytest.raises(ValueError, match="expect_hidden_size=4096"):
        build_backbone(navila_cfg(tiny_navila_dir(), expect_hidden_size=4096), 16, (4, 4))
    with pytest.raises(ValueError, match="vision tower is 16 wide"):
        build_backbone(navila_cfg(tiny_navila_dir()), 32, (4, 4))
    with pytest.raises(ValueError, match="tuned_vision_layers=2: .* after 1 layers"):
        build_backbone(navila_cfg(tiny_navila_dir(), tuned_vision_layers=2), 16, (4, 4))
    backbone = build_backbone(navila_cfg(tiny_navila_dir(), history=2), 16, (4, 4))
    backbone.attn_implementation = "flash_attention_2"
    with pytest.raises(ValueError, match="backbone.navila.attn_implementation.*FINE's token-isolation mask"):
        backbone.attach_fine(FINE.num_tokens)


def _rows(path):
    return list(csv.DictReader(open(path)))


@pytest.mark.parametrize("fine", [False, True])
def test_trains_with_and_without_fine(tmp_path, fine):
    """The trainer on demonstrations through the NaVILA processor (f_enc from the checkpoint's own
    SigLIP), each group at its own rate, FINE on and off."""
    cfg = load_experiment(TINY, [f"output_dir={tmp_path}", "backbone.name=navila",
                                 f"backbone.navila.model_dir={tiny_navila_dir()}", "backbone.navila.tuned_vision_layers=1",
                                 "backbone.vlm.max_instruction_tokens=32", f"fine.method={'fine' if fine else 'baseline'}",
                                 "train.steps=3", "train.ckpt_every=3", "train.lr_lm=1e-4", "train.lr_vision=2e-4",
                                 "train.lr_projector=3e-4", "data.synthetic.num_episodes=4",
                                 "data.synthetic.episode_length=6", "backbone.navila.gradient_checkpointing=true"])
    train(cfg, resume=False)
    log = _rows(tmp_path / "metrics.csv")
    assert len(log) == 3 and all(np.isfinite(float(r["loss"])) for r in log)
    assert float(log[0]["lr_vision"]) > 0 and float(log[0]["lr_projector"]) > float(log[0]["lr_vision"])
    assert (float(log[-1]["L_exp"]) > 0) == fine


def test_the_8b_configs_resolve():
    """experiments/navila_8b/: NaVILA's recipe (lr 1e-4 everywhere, 1 epoch, bf16 compute, vision
    layers tuned), FINE on and off, budgets; with the tiny checkpoint swapped in, the FINE config
    builds and one step trains."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "experiments" / "navila_8b"
    base = load_experiment(root / "text_baseline.yaml", [f"backbone.navila.model_dir={tiny_navila_dir()}"])
    fine = load_experiment(root / "text_fine.yaml", [f"backbone.navila.model_dir={tiny_navila_dir()}"])
    assert base.backbone.name == fine.backbone.name == "navila"
    assert base.fine.method == "baseline" and fine.fine.method == "fine"
    t = fine.train
    assert (t.lr_lm, t.lr_vision, t.epochs, t.precision, t.strategy) == (1e-4, 1e-4, 1.0, "bf16", "fsdp")
    assert fine.backbone.vlm.history_frames == 7 and fine.backbone.navila.expect_hidden_size == 4096
    assert dataclasses.replace(base.fine, method="fine") == fine.fine
    assert load_experiment(root / "d30_fine.yaml", [f"backbone.navila.model_dir={tiny_navila_dir()}"]).data.budget == "D30"
    tiny = load_experiment(root / "text_fine.yaml", [
        f"backbone.navila.model_dir={tiny_navila_dir()}", "backbone.navila.expect_hidden_size=0",
        "backbone.navila.tuned_vision_layers=1", "backbone.navila.gradient_checkpointing=false",
        "backbone.fine_readout_heads=4", "backbone.vlm.history_frames=2", "fine.num_slots=3", "fine.oae_width=16",
        "fine.qpool_width=16", "fine.oae_heads=4", "fine.qpool_heads=4", "fine.sgad_width=32", "fine.sgad_heads=4"])
    policy = build_policy(tiny.backbone, tiny.fine, feature_dim=16, grid_hw=(4, 4), text_dim=DIMS.text_dim,
                          semantic_dim=16, geometric_dim=DIMS.geometric_dim)
    out = policy(random_nav_batch(DIMS, 2, vocab=30522, seed=3))
    (out.action_loss + out.aux["exp"] + out.aux["imp"]).backward()
    assert torch.isfinite(out.action_loss) and torch.isfinite(out.aux["exp"])
