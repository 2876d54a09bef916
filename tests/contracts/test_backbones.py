"""The Backbone contract, run for every entry of ``finevln.backbones.BACKBONES`` (lerobot-style):
the protocol methods, FINE off = the plain backbone's losses bit for bit, h_t unchanged with FINE
attached, the position-id extension, a checkpoint round trip, and the agent acting in an env."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from finevln.backbones import BACKBONES, Backbone, Processor, build_backbone, build_policy
from finevln.core.actions import NUM_ACTIONS
from finevln.fine import FineConfig
from finevln.train.sources.base import random_nav_batch

from contract_cases import BACKBONE_CASES, DIMS, ENV_CASES

NAMES = sorted(BACKBONES)
FINE = FineConfig(num_slots=3, sgad_width=32, sgad_depth=1, contrastive_dim=16)
# OAE and QPool in bottleneck widths below every case's hidden size (32)
FINE_NARROW = FineConfig(num_slots=3, sgad_width=32, sgad_depth=1, contrastive_dim=16, oae_width=16, qpool_width=8)


def policy_for(cfg, fine_cfg=None):
    return build_policy(cfg, fine_cfg, feature_dim=DIMS.feature_dim, grid_hw=DIMS.grid_hw, text_dim=DIMS.text_dim,
                        semantic_dim=DIMS.semantic_dim, geometric_dim=DIMS.geometric_dim)


def test_every_backbone_has_a_contract_case():
    assert set(BACKBONES) <= set(BACKBONE_CASES), (
        f"add a tiny config for {sorted(set(BACKBONES) - set(BACKBONE_CASES))} to tests/contracts/conftest.py")


def _plain_loss(backbone, batch):
    ctx = backbone.encode_context(batch)
    hidden = backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids)
    return backbone.action_loss(backbone.query_states(hidden, ctx), None, batch)[0]


@pytest.mark.parametrize("name", NAMES)
def test_protocol_methods(name):
    cfg = BACKBONE_CASES[name]()
    backbone = build_backbone(cfg, DIMS.feature_dim, DIMS.grid_hw)
    assert isinstance(backbone, Backbone)
    chunk = type(backbone).action_chunk(cfg)
    assert isinstance(chunk, int) and chunk >= 1
    processor = backbone.processor(cfg)
    assert isinstance(processor, Processor) and processor.tokenizer_identity
    ids = processor.instruction_ids("walk past the red box and stop at the plant " * 20)
    assert all(isinstance(i, int) for i in ids) and 2 < len(ids) <= cfg.vlm.max_instruction_tokens
    groups = backbone.parameter_groups()
    assert "lm" in groups and groups["lm"]
    listed = [id(p) for params in groups.values() for p in params]
    assert len(listed) == len(set(listed)), "a parameter is in two groups"
    assert set(listed) == {id(p) for p in backbone.parameters() if p.requires_grad}
    # position ids of FINE's tokens continue after the context, for 1-D and multimodal (3, B, L) ids
    pos = torch.tensor([[0, 1, 2, 2], [0, 1, 1, 1]])
    assert backbone.extend_positions(pos, 2).tolist() == [[0, 1, 2, 2, 3, 4], [0, 1, 1, 1, 2, 3]]
    mrope = torch.stack([pos, pos * 2, pos])  # (3, B, L): a larger spatial index in the middle row
    ext = backbone.extend_positions(mrope, 2)
    assert ext.shape == (3, 2, 6) and ext[:, 0, 4:].tolist() == [[5, 6]] * 3


@pytest.mark.parametrize("name", NAMES)
def test_fine_off_gives_the_plain_backbone_losses_bit_for_bit(name):
    cfg = BACKBONE_CASES[name]()
    torch.manual_seed(3)
    via_policy = policy_for(cfg, FineConfig(method="baseline"))
    assert via_policy.fine is None
    torch.manual_seed(3)
    plain = build_backbone(cfg, DIMS.feature_dim, DIMS.grid_hw)
    opt_a = torch.optim.AdamW(via_policy.parameters(), lr=1e-3)
    opt_b = torch.optim.AdamW(plain.parameters(), lr=1e-3)
    for step in range(3):
        batch = random_nav_batch(DIMS, 4, seed=step, with_fine=False, vocab=30522)
        torch.manual_seed(100 + step)  # heads that draw noise draw the same
        loss_a = via_policy(batch).action_loss
        torch.manual_seed(100 + step)
        loss_b = _plain_loss(plain, batch)
        assert torch.equal(loss_a, loss_b), (step, loss_a.item(), loss_b.item())
        for opt, loss in ((opt_a, loss_a), (opt_b, loss_b)):
            opt.zero_grad()
            loss.backward()
            opt.step()


@pytest.mark.parametrize("fine", [FINE, FINE_NARROW], ids=["full_width", "bottleneck"])
@pytest.mark.parametrize("name", NAMES)
def test_h_t_is_unchanged_with_fine_attached(name, fine):
    cfg = BACKBONE_CASES[name]()
    torch.manual_seed(0)
    policy = policy_for(cfg, fine).eval()
    torch.manual_seed(0)
    plain = build_backbone(cfg, DIMS.feature_dim, DIMS.grid_hw).eval()
    missing, unexpected = plain.load_state_dict(policy.backbone.state_dict(), strict=False)
    assert not missing
    batch = random_nav_batch(DIMS, 3, vocab=30522)
    h_fine, tokens = policy.encode(batch)
    ctx = plain.encode_context(batch)
    h_plain = plain.query_states(plain.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)
    assert tokens.shape[1] == fine.num_tokens
    assert torch.allclose(h_fine, h_plain, atol=1e-5)  # the context never attends to FINE's tokens
    out = policy(batch, phase=1)
    assert torch.isfinite(out.action_loss) and torch.isfinite(out.aux["exp"]) and torch.isfinite(out.aux["imp"])


@pytest.mark.parametrize("name", NAMES)
def test_checkpoint_round_trip(name, tmp_path):
    from finevln.train.checkpoint import load_model_weights, save_model_weights

    cfg = BACKBONE_CASES[name]()
    torch.manual_seed(1)
    policy = policy_for(cfg, FINE)
    policy.backbone.fit_to_data(_Counts())  # buffers set from data must travel too
    save_model_weights(policy, tmp_path / "model.safetensors")
    torch.manual_seed(2)
    other = policy_for(cfg, FINE)
    load_model_weights(other, tmp_path)
    for (k, a), (k2, b) in zip(policy.state_dict().items(), other.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    batch = random_nav_batch(DIMS, 2, vocab=30522)
    policy.eval(), other.eval()
    torch.manual_seed(5)
    a = policy(batch).action_loss
    torch.manual_seed(5)
    assert torch.equal(a, other(batch).action_loss)


class _Counts:
    """What fit_to_data reads: an action histogram and samples with trajectories."""

    def action_counts(self):
        return torch.tensor([5, 50, 20, 25])

    def __len__(self):
        return 8

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        return {"trajectory": torch.randn(8, 3, generator=g), "trajectory_mask": torch.ones(8, dtype=torch.bool)}


@pytest.mark.sim
@pytest.mark.parametrize("name", NAMES)
def test_the_agent_acts_in_an_env(name, tmp_path):
    """Through the evaluator's own rollout: the backbone's command reaches the env and moves it. The
    frames go through the backbone's own processor: the embedded tower, or for Qwen2.5-VL and NaVILA
    the model's own vision encoder (56 px: the contract's 4 x 4 grid of width 16), with no tower."""
    from dataclasses import replace

    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig
    from finevln.eval.agent import PolicyAgent
    from finevln.eval.evaluator import rollout
    from finevln.train.config import ExperimentConfig

    cfg = BACKBONE_CASES[name]()
    torch.manual_seed(0)
    tower = VisionTower(VisionTowerConfig(image_size=64, grid=4, width=16, depth=1, heads=2,
                                          stem_channels=(8, 8))).eval().requires_grad_(False)
    if name.startswith("qwen2_5_vl"):
        cfg, tower = replace(cfg, qwen=replace(cfg.qwen, image_size=56)), None
    if not BACKBONES[name].processor(cfg).needs_vision_tower:
        tower = None
    policy = policy_for(cfg, FINE)
    policy.fine = policy.fine.export_for_inference()
    exp = ExperimentConfig(backbone=cfg, fine=FINE)
    agent = PolicyAgent(policy, exp, DIMS, tower, landmark_parser="rules")
    env, episode = ENV_CASES["miniworld"][1](tmp_path)
    try:
        result = rollout(env, agent, episode, max_steps=6)
    finally:
        env.close()
    assert 1 <= result["steps"] <= 6 and len(result["positions"]) >= 1
    for a in result["actions"]:
        assert a == "stop" or (isinstance(a, int) and 0 <= a < NUM_ACTIONS) or (isinstance(a, list) and len(a) == 2)
    assert np.isfinite(result["distances"]).all()
