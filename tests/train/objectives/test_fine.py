"""FINE's training step computes what the straightforward version computes, on a fixed batch, to
float tolerance (same process; nothing compared across machines):

- the step as training runs it (the loader's frame pool for the slot targets, the OAE / QPool
  attention with W_k folded into the queries, the isolation mask built block by block) against a
  reference written here: dense (B, S, Np, D) targets with zeros for the empty slots and L_exp of
  Eq. (lexp) over them, ``nn.MultiheadAttention`` itself, the mask as a dense bool then one where;
  L_action, L_exp, L_imp and every parameter's gradient;
- a gradient-balance step (each term's own backward, accumulated into ``.grad``) against
  measuring the norms first and then one backward of the sum."""

import copy
from dataclasses import replace

import pytest
import torch

import finevln.fine.blocks as blocks
import finevln.fine.module as fine_module
from finevln.train.config import load_experiment
from finevln.train.sources.base import SyntheticDataset, collate_samples
from finevln.train.loop import make_policy
from finevln.train.objectives.fine import TERMS, accumulate_term_gradients, term_gradient_norms, weighted_terms
from finevln.fine.schedule import loss_weights

from fine_reference import reference_isolation_mask
from train_helpers import REPO, TINY

torch.set_num_threads(1)


def frame_pool(dense):
    """The store loader's layout of dense targets: each supervised slot's future frame once in a
    pool, a slot -> frame index, -1 for the empty slots."""
    has = dense.future_patch_mask.any(-1)
    frame = torch.full(has.shape, -1, dtype=torch.long)
    frame[has] = torch.arange(int(has.sum()))
    return replace(dense, future_semantic=dense.future_semantic[has], future_geometric=dense.future_geometric[has],
                   future_frame=frame)


def reference_explicit(self, tokens, targets, landmark_valid):
    """Eq. (lexp) over dense targets: SGAD's predictions at the patches of B_{t+, j} scattered onto
    the (Np,) grid, ||s_hat - s||^2 + beta ||g_hat - g||^2 per patch (each / its width: the masked
    MSE), the mean over the box's
    patches, over the sample's slots in V_t, over the samples with a slot in V_t."""
    mask = targets.future_patch_mask.bool()
    valid = mask.any(-1) & landmark_valid.bool()
    b_idx, j_idx = valid.nonzero(as_tuple=True)
    s_pred, g_pred, index, inside = self.sgad(tokens[b_idx, j_idx].float(), targets.future_box[b_idx, j_idx].float(),
                                              mask[b_idx, j_idx])
    per_sample = {}
    for n, (b, j) in enumerate(zip(b_idx.tolist(), j_idx.tolist())):
        err = 0.0
        for pred, target, kind, weight in ((s_pred, targets.future_semantic, "semantic", 1.0),
                                           (g_pred, targets.future_geometric, "geometric", self.cfg.beta)):
            dense = pred.new_zeros(mask.shape[-1], pred.shape[-1]).index_copy(0, index[n][inside[n]], pred[n][inside[n]])
            diff = (dense - self._standardize(target[b, j], kind))[mask[b, j]]
            per_patch = diff.pow(2).sum(-1) / diff.shape[-1]
            err = err + weight * per_patch.mean()
        per_sample.setdefault(b, []).append(err)
    return torch.stack([torch.stack(v).mean() for v in per_sample.values()]).mean()


def mha(attn, queries, keys, key_padding_mask=None):
    return attn(queries, keys, keys, key_padding_mask=key_padding_mask, need_weights=False)[0]


@pytest.mark.parametrize("config", [TINY, REPO / "experiments" / "tiny_continuous.yaml"])
def test_the_training_step_equals_the_dense_reference(config, monkeypatch):
    cfg = load_experiment(config, ["fine.method=fine"])
    data = SyntheticDataset(cfg.data.synthetic, num_slots=cfg.fine.num_slots,
                            history_frames=cfg.backbone.vlm.history_frames, chunk=cfg.chunk)
    dense = collate_samples([data[i] for i in range(8)])
    assert 0 < int(dense.fine.future_patch_mask.any(-1).sum()) < dense.fine.future_patch_mask.shape[:2].numel()
    torch.manual_seed(0)
    policy = make_policy(cfg, data.dims).train()
    twin = copy.deepcopy(policy)
    results = []
    for model, batch, reference in ((policy, replace(dense, fine=frame_pool(dense.fine)), False), (twin, dense, True)):
        if reference:
            monkeypatch.setattr(blocks, "cross_attention", mha)
            monkeypatch.setattr(fine_module, "isolation_mask", reference_isolation_mask)
            monkeypatch.setattr(fine_module.FineModule, "_explicit", reference_explicit)
        torch.manual_seed(1)  # the continuous head draws its flow-matching noise
        out = model(batch, phase=2)
        w = loss_weights(0, 10, cfg.fine)
        (w.w_a * out.action_loss + w.w_e * out.aux["exp"] + w.w_i * out.aux["imp"]).backward()
        results.append(({"action": out.action_loss, **out.aux}, {n: p.grad for n, p in model.named_parameters()}))
    (got, got_grads), (want, want_grads) = results
    for key in ("action", "exp", "imp"):
        assert float(want[key].detach()) > 0 and torch.allclose(got[key], want[key], rtol=1e-5, atol=1e-6), key
    assert got_grads.keys() == want_grads.keys()
    for name, g in got_grads.items():
        r = want_grads[name]
        if r is None or g is None:  # OAE / QPool never form q.b_k: no gradient at all is "exactly 0"
            assert (r if r is not None else g if g is not None else torch.zeros(1)).abs().max() < 1e-6, name
            continue
        assert torch.allclose(g, r, rtol=1e-4, atol=1e-6), (name, float((g - r).abs().max()))


def test_a_balance_step_accumulates_the_gradient_of_one_backward_of_the_sum():
    cfg = load_experiment(TINY, ["fine.method=fine"])
    data = SyntheticDataset(cfg.data.synthetic, num_slots=cfg.fine.num_slots,
                            history_frames=cfg.backbone.vlm.history_frames, chunk=cfg.chunk)
    batch = collate_samples([data[i] for i in range(0, len(data), len(data) // 8)][:8])  # 8 episodes: negatives
    torch.manual_seed(0)
    policy = make_policy(cfg, data.dims).train()
    twin = copy.deepcopy(policy)
    w = loss_weights(0, 10, cfg.fine)
    norms = []
    for model, fused in ((policy, True), (twin, False)):
        terms = weighted_terms(model(batch, phase=1), w)
        params = [p for p in model.parameters() if p.requires_grad]
        shared = [p for p in model.backbone.parameters() if p.requires_grad]
        if fused:
            norms.append(accumulate_term_gradients({k: terms[k] for k in TERMS}, params, shared))
        else:  # measure (the graph kept), then the step's own backward
            norms.append(term_gradient_norms({k: terms[k] for k in TERMS}, shared))
            sum(terms.values()).backward()
    assert norms[0] == pytest.approx(norms[1], rel=1e-5) and min(norms[0].values()) > 0
    for (name, a), b in zip(policy.named_parameters(), twin.parameters()):
        assert (a.grad is None) == (b.grad is None), name
        if a.grad is not None:
            assert torch.allclose(a.grad, b.grad, rtol=1e-5, atol=1e-7), name
