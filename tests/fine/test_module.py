"""FineModule: token counts per config, aux losses, phases, export equivalence, attachment to
a tiny random-weight Hugging Face Llama."""

import pytest
import torch

from finevln.core.config import ConfigError, from_dict

from finevln.core.batch import FineTargets
from finevln.fine import FineConfig, FineInference, FineModule

torch.set_num_threads(1)

B, S, H, DT, DF, DS, DG, GRID = 4, 3, 32, 12, 10, 10, 6, (3, 3)
NP = GRID[0] * GRID[1]
SMALL = dict(num_slots=S, sgad_width=32, sgad_depth=1, sgad_heads=2, contrastive_dim=8)


def make(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = FineConfig(**{**SMALL, **kw})
    return FineModule(cfg, H, DT, DF, DS, DG, grid_hw=GRID)


def inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    boxes = torch.rand(B, S, 4, generator=g).sort(-1).values  # x0 < y0 < x1 < y1: a valid xyxy
    return dict(
        landmark_text=torch.randn(B, S, DT, generator=g),
        landmark_valid=torch.tensor([[1, 1, 0], [1, 0, 0], [1, 1, 1], [0, 0, 0]], dtype=torch.bool),
        visual_tokens=torch.randn(B, 5, H, generator=g),
        frozen_features=torch.randn(B, NP, DF, generator=g),
        current_boxes=boxes,
        current_boxes_valid=torch.tensor([[1, 0, 0], [0, 0, 0], [1, 1, 0], [0, 0, 0]], dtype=torch.bool),
    )


def targets(seed=0, k=2):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, S, NP, generator=g) > 0.5
    mask[1, 1:] = False
    return FineTargets(
        future_patch_mask=mask,
        future_semantic=torch.randn(B, S, NP, DS, generator=g),
        future_geometric=torch.randn(B, S, NP, DG, generator=g),
        future_box=torch.rand(B, S, 4, generator=g),
        positive=torch.randn(B, DS, generator=g),
        positive_valid=torch.tensor([True, True, True, False]),
        episode_index=torch.tensor([0, 0, 1, 2]),
        counterfactual=torch.randn(B, k, DS, generator=g),
        counterfactual_valid=torch.ones(B, k, dtype=torch.bool),
    )


@pytest.mark.parametrize("kw,n", [({}, S + 1), ({"implicit": False}, S), ({"explicit": False}, 1),
                                  ({"method": "baseline"}, 0), ({"method": "control"}, S + 1),
                                  ({"method": "placebo"}, S + 1)])
def test_num_tokens_and_shapes(kw, n):
    m = make(**kw)
    assert m.num_tokens == n
    tok = m.make_tokens(**inputs())
    assert tok.shape == (B, n, H)
    mask = m.extend_attention_mask(torch.ones(B, 7, dtype=torch.bool), causal=True)
    assert mask.shape == (B, 1, 7 + n, 7 + n)
    losses = m.aux_losses(tok, targets(), phase=1)
    assert set(losses) == {"exp", "imp"}
    for v in losses.values():
        assert v.ndim == 0 and torch.isfinite(v)


def test_branches_off_give_zero_with_graph():
    for kw, zero_keys in [({"implicit": False}, {"imp"}), ({"explicit": False}, {"exp"}),
                          ({"method": "control"}, {"exp", "imp"}), ({"method": "baseline"}, {"exp", "imp"})]:
        m = make(**kw)
        tok = m.make_tokens(**inputs())
        losses = m.aux_losses(tok, targets(), phase=2)
        for key in zero_keys:
            assert losses[key].item() == 0.0 and losses[key].requires_grad, (kw, key)
        sum(losses.values()).backward()
        if kw.get("method") in ("control", "baseline"):
            assert m.sgad is None and m.p_imp is None  # the control has no aux heads
        if {"exp", "imp"} - zero_keys:
            live = ({"exp", "imp"} - zero_keys).pop()
            assert losses[live].item() > 0


def test_no_valid_slot_still_backpropagates_to_every_parameter():
    m = make()
    tok = m.make_tokens(**inputs())
    t = targets()
    t.future_patch_mask[:] = False
    t.positive_valid[:] = False
    losses = m.aux_losses(tok, t, phase=1)
    assert losses["exp"].item() == 0.0 and losses["imp"].item() == 0.0
    sum(losses.values()).backward()
    assert all(p.grad is not None for p in m.parameters())  # DDP needs every parameter used


def test_landmark_valid_excludes_empty_slots():
    m = make()
    tok = m.make_tokens(**inputs())
    t = targets()
    full = m.aux_losses(tok, t, 1)["exp"]
    lv = torch.ones(B, S, dtype=torch.bool)
    lv[:, 2] = False
    t2 = targets()
    t2.future_patch_mask[:, 2] = False
    torch.testing.assert_close(m.aux_losses(tok, t, 1, landmark_valid=lv)["exp"],
                               m.aux_losses(tok, t2, 1)["exp"])
    assert full.item() != pytest.approx(m.aux_losses(tok, t2, 1)["exp"].item())


def test_counterfactuals_only_in_phase_two_and_only_when_configured():
    m = make()
    tok = m.make_tokens(**inputs())
    t = targets()
    p1, p2 = m.aux_losses(tok, t, 1)["imp"], m.aux_losses(tok, t, 2)["imp"]
    assert p2.item() > p1.item()  # more negatives
    t_none = targets()
    t_none.counterfactual_valid[:] = False
    torch.testing.assert_close(m.aux_losses(tok, t_none, 2)["imp"], p1)
    off = make(world_model_negatives=False)
    tok_off = off.make_tokens(**inputs())
    torch.testing.assert_close(off.aux_losses(tok_off, t, 2)["imp"], off.aux_losses(tok_off, t, 1)["imp"])
    t_empty = targets(k=0)
    assert torch.isfinite(m.aux_losses(tok, t_empty, 2)["imp"])


def test_isolation_switch_reaches_the_mask():
    pad = torch.ones(B, 4, dtype=torch.bool)
    on = make().extend_attention_mask(pad)[0, 0]
    off = make(isolation_mask=False).extend_attention_mask(pad)[0, 0]
    assert on[4, 4 + S] < -1e30 and off[4, 4 + S] == 0


def test_export_strips_training_parts_and_matches_eval_tokens():
    m = make()
    exported = m.export_for_inference()
    assert isinstance(exported, FineInference) and not exported.training
    names = [n for n, _ in exported.named_parameters()]
    assert names and not any(k in n for n in names for k in ("sgad", "p_imp", "target_proj"))
    counts = m.count_parameters()
    assert sum(p.numel() for p in exported.parameters()) == counts["inference_total"]
    assert counts["training_total"] == counts["inference_total"] + counts["sgad"] + counts["p_imp"]
    assert counts["inference_total"] == counts["slots_oae"] + counts["qpool"]
    m.eval()
    x = inputs()
    with torch.no_grad():
        torch.testing.assert_close(exported.make_tokens(**x), m.make_tokens(**x), rtol=0, atol=0)
        # the compiled paper keeps the detector's l_t at inference: the export reads the boxes
        no_boxes = dict(x, current_boxes_valid=torch.zeros(B, S, dtype=torch.bool))
        assert not torch.allclose(exported.make_tokens(**no_boxes), exported.make_tokens(**x))
    pad = torch.ones(B, 6, dtype=torch.bool)
    assert torch.equal(exported.extend_attention_mask(pad, causal=True), m.extend_attention_mask(pad, causal=True))
    # the weights round-trip through a fresh FineInference
    fresh = FineInference(m.cfg, H, DT, DF).eval()
    fresh.load_state_dict(m.inference_state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fresh.make_tokens(**x), m.make_tokens(**x), rtol=0, atol=0)


def test_location_token_train_vs_inference():
    x = inputs()
    no_boxes = dict(x, current_boxes_valid=torch.zeros(B, S, dtype=torch.bool))
    # the paper (default): l_t from the detector at every observation, in training and at test time
    m = make()
    with torch.no_grad():
        train_with, train_without = m.make_tokens(**x), m.make_tokens(**no_boxes)
    assert not torch.allclose(train_with[0, :S], train_without[0, :S])  # boxes used in training
    torch.testing.assert_close(train_with[:, S:], train_without[:, S:])  # implicit token never sees boxes
    exported = m.export_for_inference()
    m.eval()
    with torch.no_grad():
        torch.testing.assert_close(exported.make_tokens(**x), m.make_tokens(**x))
        assert not torch.allclose(exported.make_tokens(**x), exported.make_tokens(**no_boxes))
    with pytest.raises(ValueError, match="location_cue=detector"):  # a detector must run at test time
        exported.make_tokens(x["landmark_text"], x["landmark_valid"], x["visual_tokens"], x["frozen_features"])
    # the no-detector variant: trained with the no-box token, tested with it (train = test)
    none = make(location_cue="none")
    with torch.no_grad():
        torch.testing.assert_close(none.make_tokens(**x), none.make_tokens(**no_boxes))  # training: no box
        blind = none.export_for_inference()
        torch.testing.assert_close(blind.make_tokens(x["landmark_text"], x["landmark_valid"], x["visual_tokens"],
                                                     x["frozen_features"]), none.eval().make_tokens(**no_boxes))


def test_bad_shapes_name_the_input():
    m = make()
    x = inputs()
    with pytest.raises(ValueError, match="landmark_text"):
        m.make_tokens(**dict(x, landmark_text=torch.randn(B, S + 1, DT)))
    with pytest.raises(ValueError, match="frozen_features"):
        m.make_tokens(**dict(x, frozen_features=torch.randn(B, NP, DF + 1)))
    tok = m.make_tokens(**x)
    t = targets()
    t.future_semantic = torch.randn(B, S, NP + 1, DS)
    with pytest.raises(ValueError, match="future_semantic"):
        m.aux_losses(tok, t, 1)
    with pytest.raises(ValueError, match="processed_tokens"):
        m.aux_losses(tok[:, :-1], targets(), 1)
    with pytest.raises(ValueError, match="oae_heads"):
        FineModule(FineConfig(oae_heads=5), H, DT, DF, DS, DG)


def test_attach_to_tiny_llama_and_backpropagate():
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    llama = transformers.LlamaModel(transformers.LlamaConfig(
        hidden_size=H, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, vocab_size=64, max_position_embeddings=64))
    m = make()
    x = inputs()
    context = torch.randn(B, 8, H)
    pad = torch.ones(B, 8, dtype=torch.bool)
    pad[0, -3:] = False
    tok = m.make_tokens(**x)
    hidden = llama(inputs_embeds=torch.cat([context, tok], 1),
                   attention_mask=m.extend_attention_mask(pad, causal=True), use_cache=False).last_hidden_state
    ctx_h, exp_h, imp_h = m.split_outputs(hidden)
    assert ctx_h.shape == (B, 8, H) and exp_h.shape == (B, S, H) and imp_h.shape == (B, 1, H)
    losses = m.aux_losses(hidden[:, -m.num_tokens:], targets(), phase=2, landmark_valid=x["landmark_valid"])
    (losses["exp"] + losses["imp"]).backward()
    for part in (m.core.oae, m.core.qpool, m.sgad, m.p_imp):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())
    assert llama.layers[0].self_attn.q_proj.weight.grad.abs().sum() > 0


def test_standardized_targets_make_lexp_invariant_to_teacher_scale():
    """With fitted statistics, an affine rescaling of a teacher (per channel) leaves L_exp and
    L_imp unchanged; without standardisation it does not."""
    from dataclasses import replace

    tg = targets(1)
    scale_s, shift_s = torch.linspace(0.5, 40.0, DS), torch.linspace(-3.0, 7.0, DS)
    scale_g, shift_g = torch.linspace(2.0, 90.0, DG), torch.linspace(10.0, 1.0, DG)
    big = replace(tg, future_semantic=tg.future_semantic * scale_s + shift_s,
                  future_geometric=tg.future_geometric * scale_g + shift_g,
                  positive=tg.positive * scale_s + shift_s, counterfactual=tg.counterfactual * scale_s + shift_s)
    tokens = torch.randn(B, S + 1, H, generator=torch.Generator().manual_seed(3))

    def losses(module, t):
        module.eval()
        out = module.aux_losses(tokens, t, phase=2)
        return out["exp"].item(), out["imp"].item()

    m = make(4)
    ref = losses(m, tg)  # identity statistics
    m.set_target_statistics({"semantic_mean": shift_s, "semantic_std": scale_s,
                             "geometric_mean": shift_g, "geometric_std": scale_g})
    assert losses(m, big) == pytest.approx(ref, rel=1e-4)
    raw = make(4, standardize_targets=False)
    raw.set_target_statistics({"semantic_mean": shift_s, "semantic_std": scale_s})
    assert losses(raw, big)[0] > 10 * ref[0]
    with pytest.raises(ValueError, match="semantic_mean"):
        m.set_target_statistics({"semantic_mean": torch.zeros(DS + 1)})


def test_teacher_statistics_come_from_valid_future_patches_only():
    from finevln.core.statistics import teacher_statistics

    g = torch.Generator().manual_seed(0)
    samples = []
    for i in range(6):
        mask = torch.zeros(S, NP, dtype=torch.bool)
        mask[0, : i + 1] = True
        sem = torch.full((S, NP, DS), 1e6)  # outside the mask: must not count
        geo = torch.full((S, NP, DG), -1e6)
        sem[mask] = 2.0 + 3.0 * torch.randn(int(mask.sum()), DS, generator=g)
        geo[mask] = -1.0 + 0.5 * torch.randn(int(mask.sum()), DG, generator=g)
        samples.append({"fine.future_patch_mask": mask, "fine.future_semantic": sem, "fine.future_geometric": geo})
    stats = teacher_statistics(samples)
    allsem = torch.cat([s["fine.future_semantic"][s["fine.future_patch_mask"]] for s in samples])
    assert torch.allclose(stats["semantic_mean"], allsem.mean(0), atol=1e-5)
    assert torch.allclose(stats["semantic_std"], allsem.std(0, unbiased=False), atol=1e-4)
    assert stats["geometric_mean"].abs().max() < 5  # the -1e6 fill outside the mask is ignored
    assert teacher_statistics([{"action": torch.tensor(1)}]) is None


def _block_by_hand(block, queries, keys):
    """The full-width block of Eq. (explicit_init) / (implicit_init), written out."""
    kv = block.kv_norm(keys)
    g = queries + block.attn(queries, kv, kv, need_weights=False)[0]
    return g + block.ffn.fc2(block.ffn.act(block.ffn.fc1(block.ffn_norm(g))))


def test_width_zero_is_the_full_width_block_unchanged():
    """fine.oae_width = fine.qpool_width = 0 (the default) builds exactly the blocks of before the
    option existed: no projections, the same parameter count, the paper's formula (to float
    rounding: the block's attention folds W_k into the queries, ``blocks.cross_attention``); a
    width equal to H is the same module."""
    m = make()
    assert not any(".down." in k or ".up." in k for k in m.state_dict())
    block = m.core.oae.block
    per_block = lambda kv: (2 * kv + 2 * H * H + 2 * H * kv + 4 * H  # kv_norm, attention (q, out; k, v)
                            + 2 * H + 4 * H * H + 4 * H + 4 * H * H + H)  # ffn_norm, fc1, fc2 (mlp_ratio 4)
    assert sum(p.numel() for p in block.parameters()) == per_block(H)
    assert sum(p.numel() for p in m.core.qpool.block.parameters()) == per_block(DF)
    q, k = torch.randn(B, S, H), torch.randn(B, 7, H)
    torch.testing.assert_close(block(q, k), _block_by_hand(block, q, k))
    same = make(oae_width=H, qpool_width=H)
    assert same.state_dict().keys() == m.state_dict().keys()
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), same.state_dict().values()))
    x = inputs()
    torch.manual_seed(4)
    a = m.make_tokens(**x)
    torch.manual_seed(4)
    assert torch.equal(a, same.make_tokens(**x))


def test_bottleneck_width_has_fewer_parameters_and_trains():
    full, narrow = make(), make(oae_width=8, qpool_width=8)
    c_full, c_narrow = full.count_parameters(), narrow.count_parameters()
    assert c_narrow["slots_oae"] < c_full["slots_oae"] and c_narrow["qpool"] < c_full["qpool"]
    assert c_narrow["inference_total"] < c_full["inference_total"] and c_narrow["sgad"] == c_full["sgad"]
    assert narrow.core.oae.block.attn.embed_dim == 8 and narrow.core.qpool.block.ffn.fc1.out_features == 32
    x = inputs()
    tokens = narrow.make_tokens(**x)
    assert tokens.shape == (B, S + 1, H)
    before = {n: p.detach().clone() for n, p in narrow.named_parameters()}
    opt = torch.optim.AdamW(narrow.parameters(), lr=1e-2)
    aux = narrow.aux_losses(tokens, targets(), 2, x["landmark_valid"])
    (aux["exp"] + aux["imp"] + tokens.pow(2).mean()).backward()
    block_params = [n for n, _ in narrow.named_parameters() if ".block." in n]
    assert any(".down." in n for n in block_params) and any(".up." in n for n in block_params)
    for n, p in narrow.named_parameters():
        if ".block." in n:
            assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, n
    opt.step()
    assert all(not torch.equal(before[n], p) for n, p in narrow.named_parameters() if ".block." in n)
    # the export carries the projections
    fresh = FineInference(narrow.cfg, H, DT, DF).eval()
    fresh.load_state_dict(narrow.inference_state_dict())
    narrow.eval()
    with torch.no_grad():
        torch.testing.assert_close(fresh.make_tokens(**x), narrow.make_tokens(**x), rtol=0, atol=0)


def test_bottleneck_width_is_validated():
    with pytest.raises(ConfigError, match="fine.oae_width: must be >= 0"):
        from_dict(FineConfig, {"oae_width": -1}, "fine")
    with pytest.raises(ConfigError, match="fine.qpool_width: 6 is not divisible by qpool_heads=4"):
        from_dict(FineConfig, {"qpool_width": 6}, "fine")
    with pytest.raises(ValueError, match="fine.oae_width=64 is wider than the backbone hidden size 32"):
        make(oae_width=64)
    # with a bottleneck, the heads must divide the width, not H
    assert make(oae_heads=3, oae_width=6, qpool_heads=3, qpool_width=6).core.oae.block.attn.num_heads == 3


def test_a_frame_pool_gives_the_dense_targets_loss_and_gradients():
    """The store's loader hands L_exp a pool of the batch's distinct future frames and a slot ->
    frame index (FineTargets.future_frame) instead of dense (B, S, Np, D) targets: the loss and
    every gradient are those of the dense targets it stands for."""
    from dataclasses import replace

    dense = targets(seed=3)
    # Slots 0 and 1 of sample 0 see the same future frame; sample 1's empty slots have none.
    dense.future_semantic[0, 1] = dense.future_semantic[0, 0]
    dense.future_geometric[0, 1] = dense.future_geometric[0, 0]
    frame = torch.full((B, S), -1, dtype=torch.long)
    sem, geo = [], []
    for b in range(B):
        for j in range(S):
            if not dense.future_patch_mask[b, j].any():
                continue
            if b == 0 and j == 1:
                frame[b, j] = frame[0, 0]
                continue
            frame[b, j] = len(sem)
            sem.append(dense.future_semantic[b, j])
            geo.append(dense.future_geometric[b, j])
    pooled = replace(dense, future_semantic=torch.stack(sem), future_geometric=torch.stack(geo), future_frame=frame)
    assert pooled.future_semantic.shape[0] < B * S
    has = dense.future_patch_mask.any(-1)
    assert torch.equal(pooled.slot_targets("semantic")[has], dense.future_semantic[has])
    assert not pooled.slot_targets("geometric")[~has].any()
    grads = []
    for t in (dense, pooled):
        m = make(seed=1)
        tok = m.make_tokens(**inputs())
        loss = m.aux_losses(tok, t, phase=1, landmark_valid=inputs()["landmark_valid"])["exp"]
        loss.backward()
        grads.append((loss.detach(), [p.grad.clone() for p in m.parameters() if p.grad is not None]))
    assert grads[0][0] > 0 and torch.equal(grads[0][0], grads[1][0])  # bit for bit: the same gathered values
    assert len(grads[0][1]) == len(grads[1][1])
    assert all(torch.equal(a, b) for a, b in zip(grads[0][1], grads[1][1]))
    bad = replace(pooled, future_frame=torch.full((B, S), -1, dtype=torch.long))
    with pytest.raises(ValueError, match="future_frame"):
        m.aux_losses(m.make_tokens(**inputs()), bad, phase=1)
