import math

import pytest
import torch

from finevln.backbones import BACKBONES, Backbone, FinePolicy, build_backbone, build_policy
from finevln.backbones.lm_adapter import LMAdapter
from finevln.backbones.base import causal_context_mask, real_positions
from finevln.backbones.config import BackboneConfig, DiscreteHeadConfig, VLMConfig
from finevln.core.motion import relative_waypoints, waypoint_to_motion
from finevln.backbones.discrete.modeling import rebalance_weights
from finevln.core.config import ConfigError, from_dict
from finevln.train.sources.base import random_nav_batch

from backbone_helpers import tiny_backbone, tiny_fine


# the embedded policies (the small VLM); the Qwen2.5-VL entries have their own tests
# (tests/backbones/test_qwen2_5_vl.py) and every entry runs the contract (tests/contracts)
# the embedded backbones: not built from a model directory (the Qwen2.5-VL and NaVILA backbones are)
EMBEDDED = sorted(n for n in BACKBONES if not issubclass(BACKBONES[n], LMAdapter))


def policy_for(cfg, dims, fine_cfg=None):
    return build_policy(cfg, fine_cfg, feature_dim=dims.feature_dim, grid_hw=dims.grid_hw, text_dim=dims.text_dim,
                        semantic_dim=dims.semantic_dim, geometric_dim=dims.geometric_dim)


@pytest.mark.parametrize("name", EMBEDDED)
@pytest.mark.parametrize("lm", ["llama", "qwen2"])
def test_backbones_satisfy_protocol_and_train(name, lm, dims):
    torch.manual_seed(0)
    backbone = build_backbone(tiny_backbone(name, lm), dims.feature_dim, dims.grid_hw)
    assert isinstance(backbone, Backbone)
    batch = random_nav_batch(dims, 3, with_fine=False)
    ctx = backbone.encode_context(batch)
    lc = 12 + 2 * 1 + 16 + backbone.vlm.num_queries
    assert ctx.inputs_embeds.shape == (3, lc, 32)
    assert ctx.mask4d.shape == (3, 1, lc, lc) and ctx.mask4d.dtype == torch.float32
    assert ctx.visual_tokens.shape == (3, 16, 32) and ctx.patch_features.shape == (3, 16, dims.feature_dim)
    hidden = backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids)
    h_t = backbone.query_states(hidden, ctx)
    loss, parts = backbone.action_loss(h_t, None, batch)
    assert torch.isfinite(loss) and loss.ndim == 0
    loss.backward()
    assert backbone.vlm.lm.layers[0].self_attn.q_proj.weight.grad.abs().sum() > 0
    assert backbone.vlm.projector[0].weight.grad.abs().sum() > 0


def test_context_mask_blocks_padding_and_is_causal():
    valid = torch.tensor([[True, False, True, True], [True, True, True, True]])
    mask = causal_context_mask(valid)[:, 0]
    allowed = mask == 0
    assert not allowed[:, :, 1][0].any()  # nobody reads the padding column
    assert allowed[0, 1].any()  # the padding row is not fully blocked (no NaN in softmax)
    assert torch.equal(allowed[1], torch.ones(4, 4, dtype=torch.bool).tril())
    assert not allowed[0, 2, 3]  # causal among real tokens
    assert real_positions(valid).tolist() == [[0, 0, 1, 2], [0, 1, 2, 3]]


@pytest.mark.parametrize("name", EMBEDDED)
def test_padded_history_frames_do_not_change_h_t(name, dims):
    torch.manual_seed(0)
    backbone = build_backbone(tiny_backbone(name), dims.feature_dim, dims.grid_hw).eval()
    batch = random_nav_batch(dims, 2, with_fine=False)
    batch.history_mask[:] = torch.tensor([[False, True], [False, False]])

    def h_t(b):
        ctx = backbone.encode_context(b)
        return backbone.query_states(backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)

    before = h_t(batch)
    batch.history_features[:, 0] += 100.0  # padded frames only
    assert torch.allclose(before, h_t(batch), atol=1e-5)
    batch.history_features[0, 1] += 1.0  # a real frame
    assert not torch.allclose(before[0], h_t(batch)[0], atol=1e-4)


@pytest.mark.parametrize("name", EMBEDDED)
def test_fine_attaches_without_changing_the_head_or_the_context(name, dims):
    cfg = tiny_backbone(name)
    torch.manual_seed(0)
    policy = policy_for(cfg, dims, tiny_fine())
    assert policy.num_fine_tokens == 3 + 1
    torch.manual_seed(0)
    plain = build_backbone(cfg, dims.feature_dim, dims.grid_hw)
    missing, unexpected = plain.load_state_dict(policy.backbone.state_dict(), strict=False)
    assert not missing and all(k.startswith("fine_readout.") for k in unexpected)
    batch = random_nav_batch(dims, 3)
    policy.eval(), plain.eval()
    h_fine, tokens = policy.encode(batch)
    ctx = plain.encode_context(batch)
    h_plain = plain.query_states(plain.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)
    assert tokens.shape == (3, 4, 32)
    # context rows never see FINE tokens, so h_t is the plain backbone's
    assert torch.allclose(h_fine, h_plain, atol=1e-5)
    # the head keeps its interface: h_t (B, Q, H) in; FINE's readout starts as the identity
    if name == "discrete":
        assert torch.allclose(policy.backbone.logits(h_fine, tokens), plain.logits(h_plain, None), atol=1e-5)
    else:
        assert torch.allclose(policy.backbone.condition(h_fine, tokens), plain.condition(h_plain, None), atol=1e-5)
    # training moves the readout, after which the head depends on the FINE tokens
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-2)
    for _ in range(2):
        out = policy(batch, phase=1)
        loss = out.action_loss + out.aux["exp"] + out.aux["imp"]
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert policy.backbone.fine_readout.attn.out_proj.weight.abs().sum() > 0
    groups = policy.parameter_groups()
    fine_ids = {id(p) for p in policy.fine.parameters()} | {id(p) for p in policy.backbone.fine_readout.parameters()}
    assert {id(p) for p in groups["fine"]} == fine_ids
    assert not fine_ids & {id(p) for p in groups["lm"]}


def test_discrete_policy_overfits_a_batch(dims):
    torch.manual_seed(0)
    policy = policy_for(tiny_backbone("discrete", chunk=2), dims)
    batch = random_nav_batch(dims, 8, with_fine=False, seed=1)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(80):
        loss = policy(batch).action_loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05
    assert torch.equal(policy.eval().act(batch), batch.action)


def test_continuous_policy_overfits_trajectories_and_stop(dims):
    torch.manual_seed(0)
    policy = policy_for(tiny_backbone("continuous"), dims)
    batch = random_nav_batch(dims, 6, with_fine=False, seed=2)
    batch.trajectory_mask[:] = True
    batch.stop[:] = torch.tensor([1.0, 0, 0, 0, 0, 1.0])
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    first = None
    for _ in range(400):
        loss = policy(batch).action_loss
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.1 * first
    traj, stop_prob = policy.eval().act(batch)
    # sampled from x0 = 0 with 5 Euler steps; targets have a mean magnitude of about 0.25
    assert (traj - batch.trajectory).abs().mean() < 0.1
    assert torch.equal(stop_prob > 0.5, batch.stop > 0.5)


def test_rebalance_weights_are_normalised_and_favour_stop():
    counts = torch.tensor([10, 600, 200, 190])
    freq = counts / counts.sum()
    for mode in ("none", "inverse_frequency", "inverse_sqrt_frequency"):
        w = rebalance_weights(counts, mode, (1, 1, 1, 1))
        assert math.isclose(float((w * freq).sum()), 1.0, rel_tol=1e-5)
    w = rebalance_weights(counts, "inverse_sqrt_frequency", (1, 1, 1, 1))
    assert w[0] > w[2] > w[1]
    assert torch.allclose(rebalance_weights(counts, "inverse_frequency", (1,) * 4) * freq, torch.full((4,), 0.25))


def test_waypoints_and_controller_by_hand():
    # start at the origin facing -z (yaw = pi/2); forward 0.25 m, then turn left 15 degrees
    yaws = [math.pi / 2, math.pi / 2, math.pi / 2 + math.radians(15)]
    positions = [[0, 0, 0], [0, 0, -0.25], [0, 0, -0.25]]
    traj, mask = relative_waypoints(positions, yaws, 0, 4)
    assert mask.tolist() == [True, True, False, False]
    assert traj[0].tolist() == pytest.approx([0.25, 0.0, 0.0], abs=1e-6)
    assert traj[1].tolist() == pytest.approx([0.25, 0.0, math.radians(15)], abs=1e-6)
    assert waypoint_to_motion(torch.tensor([[0.25, 0.0, 0.0]])) == pytest.approx((0.25, 0.0))
    assert waypoint_to_motion(torch.tensor([[0.0, 0.01, -0.26]])) == pytest.approx((0.0, -0.26))
    assert waypoint_to_motion(torch.tensor([[0.3, 0.3, 0.0]])) == pytest.approx((math.hypot(0.3, 0.3), math.pi / 4))
    # a point to the agent's left (yaw = 0 faces +x, left is -z)
    traj, _ = relative_waypoints([[0, 0, 0], [0, 0, -1.0]], [0.0, 0.0], 0, 1)
    assert traj[0].tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)


def test_bad_input_is_named(dims):
    from finevln.train.config import ExperimentConfig

    with pytest.raises(ConfigError, match="known backbones: " + ", ".join(sorted(BACKBONES))):
        from_dict(ExperimentConfig, {"backbone": {"name": "transformer"}})
    with pytest.raises(ConfigError, match="known fields"):
        from_dict(BackboneConfig, {"vlm": {"hidden": 3}})
    with pytest.raises(ConfigError, match="backbone.discrete.rebalance: 'upsample' is not one of"):
        from_dict(DiscreteHeadConfig, {"rebalance": "upsample"}, "backbone.discrete")
    backbone = build_backbone(tiny_backbone("discrete", chunk=2), dims.feature_dim, dims.grid_hw)
    batch = random_nav_batch(dims, 2, with_fine=False)
    batch.current_features = batch.current_features[:, :5]
    with pytest.raises(ValueError, match="batch.current_features has shape"):
        backbone.encode_context(batch)
    batch = random_nav_batch(dims, 2, with_fine=False)
    batch.action_chunk = batch.action_chunk.clone()
    batch.action_chunk[:, 0] = (batch.action + 1) % 4
    ctx = backbone.encode_context(batch)
    h = backbone.query_states(backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)
    with pytest.raises(ValueError, match="action_chunk"):
        backbone.action_loss(h, None, batch)
    policy = FinePolicy(build_backbone(tiny_backbone("discrete"), dims.feature_dim, dims.grid_hw),
                        policy_for(tiny_backbone("discrete"), dims, tiny_fine()).fine)
    with pytest.raises(ValueError, match="no FineTargets"):
        policy(random_nav_batch(dims, 2, with_fine=False))


def test_frozen_minilm_word_embeddings_stay_out_of_checkpoints_and_optimizer(dims):
    from finevln.encoders.text import load_tokenizer

    cfg = tiny_backbone("discrete", text_embedding="minilm_frozen", vocab_size=30522)
    backbone = build_backbone(cfg, dims.feature_dim, dims.grid_hw)
    assert backbone.vlm.word_embeddings.shape == (30522, 384)
    assert "vlm.word_embeddings" not in backbone.state_dict()
    assert all(p.requires_grad for p in FinePolicy(backbone).parameter_groups()["lm"])
    assert not any(p is backbone.vlm.word_embeddings for p in backbone.parameters())
    ids = load_tokenizer()(["walk past the red box and stop at the plant"], return_tensors="pt")["input_ids"]
    batch = random_nav_batch(dims, 1, instruction_tokens=ids.shape[1], vocab=30522, with_fine=False)
    batch.instruction_ids = ids
    emb = backbone.vlm.embed_instruction(ids)
    same_word = (ids[0] == ids[0, 3]).nonzero().flatten()  # a repeated token embeds identically
    assert emb.shape == (1, ids.shape[1], 32) and torch.allclose(emb[0, same_word[0]], emb[0, same_word[-1]])
    loss = FinePolicy(backbone)(batch).action_loss
    assert torch.isfinite(loss)


def test_contextual_minilm_instruction_states_are_frozen_contextual_and_cached(dims):
    from finevln.encoders.text import load_tokenizer

    cfg = tiny_backbone("discrete", text_embedding="minilm_contextual", vocab_size=30522)
    backbone = build_backbone(cfg, dims.feature_dim, dims.grid_hw)
    assert not any("bert" in k or "encoder.layer" in k for k in backbone.state_dict())  # not in checkpoints
    enc = backbone.vlm._instruction_encoder[0]
    assert not any(p is q for p in FinePolicy(backbone).parameters() for q in enc.model.parameters())
    tok = load_tokenizer()(["walk past the red box and stop at the plant", "go to the blue ball"],
                           padding=True, return_tensors="pt")
    ids, mask = tok["input_ids"], tok["attention_mask"].bool()
    emb = backbone.vlm.embed_instruction(ids, mask)
    assert emb.shape == (2, ids.shape[1], 32)
    # contextual: "the" gets a different state in each position (the frozen word table would not)
    the = (ids[0] == ids[0, 3]).nonzero().flatten()
    assert len(the) >= 2 and not torch.allclose(emb[0, the[0]], emb[0, the[-1]])
    # each distinct instruction is encoded once: the unpadded second one is served from the cache
    alone = backbone.vlm.embed_instruction(ids[1:, : int(mask[1].sum())], mask[1:, : int(mask[1].sum())])
    assert torch.allclose(alone[0], emb[1, : int(mask[1].sum())], atol=1e-5)
    assert len(enc._cache) == 2
    batch = random_nav_batch(dims, 2, instruction_tokens=ids.shape[1], vocab=30522, with_fine=False)
    batch.instruction_ids, batch.instruction_mask = ids, mask
    loss = FinePolicy(backbone)(batch).action_loss
    loss.backward()
    assert torch.isfinite(loss) and backbone.vlm.text_proj.weight.grad is not None
    with pytest.raises(ValueError, match="prefix"):
        backbone.vlm.embed_instruction(ids, mask.flip(1))


def test_fit_to_data_sets_class_weights_and_waypoint_statistics(dims):
    from finevln.core.statistics import trajectory_statistics
    from finevln.train.config import SyntheticDataConfig
    from finevln.train.sources.base import SyntheticDataset

    data = SyntheticDataset(SyntheticDataConfig(num_episodes=3, episode_length=10, feature_dim=16, grid=4, text_dim=16),
                            num_slots=3, history_frames=2, chunk=4)
    mean, std = trajectory_statistics(data, 4)
    real = [(data[i]["trajectory"][1], data[i]["trajectory_mask"][1]) for i in range(len(data))]
    second = torch.stack([t for t, m in real if m])
    assert torch.allclose(mean[1], second.mean(0), atol=1e-5)
    assert torch.allclose(std[1], second.std(0, unbiased=False), atol=1e-5)
    cont = build_backbone(tiny_backbone("continuous"), dims.feature_dim, dims.grid_hw)
    cont.fit_to_data(data)
    assert torch.allclose(cont.trajectory_mean, mean) and (cont.trajectory_std >= 0.05).all()
    assert "trajectory_std" in cont.state_dict()  # the agent gets the statistics from the checkpoint
    disc = build_backbone(tiny_backbone("discrete"), dims.feature_dim, dims.grid_hw)
    disc.head_cfg = DiscreteHeadConfig(rebalance="inverse_frequency")
    disc.fit_to_data(data)
    counts = data.action_counts().float()
    assert torch.allclose(disc.class_weights * counts / counts.sum(), torch.full((4,), 0.25) * (counts > 0), atol=1e-5)


@pytest.mark.parametrize("std", [0.02, 0.1])
def test_init_std_sets_the_language_models_initial_weights(std, dims):
    torch.manual_seed(0)
    backbone = build_backbone(tiny_backbone("discrete", init_std=std), dims.feature_dim, dims.grid_hw)
    w = torch.cat([m.weight.detach().flatten() for m in backbone.vlm.lm.modules() if isinstance(m, torch.nn.Linear)])
    assert abs(float(w.std()) - std) < 0.15 * std
    with pytest.raises(ConfigError, match="backbone.vlm.init_std"):
        tiny_backbone("discrete", init_std=0.0)


@pytest.mark.parametrize("name", EMBEDDED)
def test_frames_first_puts_the_instruction_after_the_current_frame(name, dims):
    torch.manual_seed(0)
    backbone = build_backbone(tiny_backbone(name, context_order="frames_first"), dims.feature_dim, dims.grid_hw).eval()
    batch = random_nav_batch(dims, 2, with_fine=False)
    batch.instruction_mask[0, 5:] = False  # the first sample's instruction is shorter: padding before the queries
    ctx = backbone.encode_context(batch)
    types = backbone.vlm.type_embedding.weight
    frames = dims.history_frames * 1 + 16  # history tokens, then the current frame's patches
    li = batch.instruction_ids.shape[1]
    text = backbone.vlm.embed_instruction(batch.instruction_ids, batch.instruction_mask) + types[0]
    assert torch.allclose(ctx.inputs_embeds[:, frames:frames + li], text)
    assert torch.equal(ctx.valid[:, frames:frames + li], batch.instruction_mask.bool())
    assert ctx.query_index.tolist() == list(range(frames + li, frames + li + backbone.vlm.num_queries))

    def h_t(b):
        c = backbone.encode_context(b)
        return backbone.query_states(backbone.run_lm(c.inputs_embeds, c.mask4d, c.position_ids), c)

    before = h_t(batch)
    batch.instruction_ids[0, 5:] = (batch.instruction_ids[0, 5:] + 1) % 2048  # padding ids only
    assert torch.allclose(before, h_t(batch), atol=1e-5)
    batch.instruction_ids[0, 2] = (batch.instruction_ids[0, 2] + 1) % 2048  # a real word
    assert not torch.allclose(before[0], h_t(batch)[0], atol=1e-4)
    # FINE attaches after the queries as in the default order, and trains
    policy = policy_for(tiny_backbone(name, context_order="frames_first"), dims, tiny_fine())
    out = policy(random_nav_batch(dims, 3), phase=1)
    (out.action_loss + out.aux["exp"] + out.aux["imp"]).backward()
    assert torch.isfinite(out.action_loss)


def test_every_vlm_field_is_part_of_the_run_key_and_the_pretrained_identity():
    from types import SimpleNamespace

    from finevln.core.config import run_key, to_dict
    from finevln.qa_pretraining.pretrain import identity
    from finevln.train.config import ExperimentConfig

    cfg = ExperimentConfig()
    vlm = SimpleNamespace(num_queries=1, feature_dim=8, grid_hw=(2, 2))
    assert identity(cfg.backbone, vlm, "tower")["backbone.vlm"] == to_dict(VLMConfig())  # defaults included
    for field, value in (("init_std", 0.1), ("context_order", "frames_first")):
        other = from_dict(ExperimentConfig, {"backbone": {"vlm": {field: value}}})
        assert run_key(cfg) != run_key(other)
        assert identity(cfg.backbone, vlm, "tower") != identity(other.backbone, vlm, "tower")


def test_minilm_language_model_is_the_pretrained_encoder_and_trains_under_the_vlm_mask(dims):
    """``backbone.vlm.lm: minilm``: the bundled all-MiniLM-L6-v2 layers as the VLM's LM. On text
    alone under a full mask it is exactly MiniLM's encoder (the words enter as its own input
    embeddings: text_proj starts as the identity); in the policy it runs under the causal
    context mask and takes gradients; a shape MiniLM does not have is refused."""
    from transformers import BertModel

    from finevln.backbones.small_vlm.vlm import _minilm_word_embeddings, build_language_model
    from finevln.encoders.text import default_model_path

    cfg = VLMConfig(lm="minilm", hidden_size=384, num_heads=12, num_layers=2, max_positions=512)
    lm = build_language_model(cfg).eval()
    ids = torch.tensor([[101, 3328, 2627, 1996, 2417, 3482, 102]])
    bert = BertModel.from_pretrained(str(default_model_path()), local_files_only=True, num_hidden_layers=2).eval()
    with torch.no_grad():
        ref = bert(input_ids=ids).last_hidden_state
        out = lm(inputs_embeds=_minilm_word_embeddings()[ids], attention_mask=torch.zeros(1, 1, 7, 7),
                 position_ids=torch.arange(7)[None]).last_hidden_state
    assert torch.allclose(ref, out, atol=1e-4)
    # the VLM's mask is applied (a layer that dropped it would attend both ways), the same with
    # either attention implementation
    torch.manual_seed(0)
    x = torch.randn(2, 6, 384)
    mask = causal_context_mask(torch.ones(2, 6, dtype=torch.bool))
    pos = torch.arange(6)[None]
    outs = []
    for impl in ("eager", "sdpa"):
        m = build_language_model(VLMConfig(lm="minilm", hidden_size=384, num_heads=12, num_layers=2,
                                           max_positions=512, attn_implementation=impl)).eval()
        with torch.no_grad():
            a = m(inputs_embeds=x, attention_mask=mask, position_ids=pos).last_hidden_state
            y = x.clone()
            y[:, -1] += torch.randn(2, 384)  # not a constant: the embedding LayerNorm would remove it
            b = m(inputs_embeds=y, attention_mask=mask, position_ids=pos).last_hidden_state
        assert torch.allclose(a[:, :-1], b[:, :-1], atol=1e-5) and not torch.allclose(a[:, -1], b[:, -1], atol=1e-3)
        outs.append(a)
    assert torch.allclose(outs[0], outs[1], atol=1e-4)

    torch.manual_seed(0)
    bcfg = tiny_backbone("discrete", lm="minilm", hidden_size=384, num_heads=12, num_layers=1, max_positions=512,
                         text_embedding="minilm_frozen", vocab_size=30522)
    backbone = build_backbone(bcfg, dims.feature_dim, dims.grid_hw)
    assert torch.equal(backbone.vlm.text_proj.weight, torch.eye(384))
    batch = random_nav_batch(dims, 2, with_fine=False)
    ctx = backbone.encode_context(batch)
    h_t = backbone.query_states(backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)
    loss, _ = backbone.action_loss(h_t, None, batch)
    loss.backward()
    assert backbone.vlm.lm.layers[0].attention.self.query.weight.grad.abs().sum() > 0
    assert backbone.vlm.projector[0].weight.grad.abs().sum() > 0
    for bad, field in ((dict(hidden_size=256, num_heads=4), "backbone.vlm.lm"),
                       (dict(hidden_size=384, num_heads=12, num_layers=7, max_positions=512), "backbone.vlm.num_layers"),
                       (dict(hidden_size=384, num_heads=12, max_positions=1024), "backbone.vlm.max_positions"),
                       (dict(hidden_size=384, num_heads=12, max_positions=512, init_std=0.1), "backbone.vlm.init_std")):
        with pytest.raises(ConfigError, match=field):
            from_dict(VLMConfig, {"lm": "minilm", **bad}, "backbone.vlm")
