"""Eq. (lexp) and Eq. (infonce) as pure functions, checked by hand and against the paper's
indexing rules."""

import math

import pytest
import torch
import torch.nn.functional as F

from finevln.fine.losses import explicit_loss, implicit_infonce, infonce_negative_mask

torch.set_num_threads(1)


def _hand_example():
    """B = 2, S = 3, Np = 4, Ds = 2, Dg = 1. Sample 0 has slots 0 and 1 valid, slot 2 has
    mu = 0; sample 1 has an empty V_t. Worked out below: L_exp = 6.0 with beta = 0.5."""
    B, S, Np = 2, 3, 4
    s_hat = torch.zeros(B, S, Np, 2)
    g_hat = torch.zeros(B, S, Np, 1)
    s = torch.full((B, S, Np, 2), 100.0)  # outside the boxes: huge, must not count
    g = torch.full((B, S, Np, 1), 100.0)
    mask = torch.zeros(B, S, Np, dtype=torch.bool)
    # slot 0: patches {0, 1}: ||s||^2 = 1, 2; beta ||g||^2 = 0.5 * 4, 0 -> (3 + 2) / 2 = 2.5
    mask[0, 0, [0, 1]] = True
    s[0, 0, 0] = torch.tensor([1.0, 0.0])
    s[0, 0, 1] = torch.tensor([1.0, 1.0])
    g[0, 0, 0] = 2.0
    g[0, 0, 1] = 0.0
    # slot 1: patch {2}: 9 + 0.5 * 1 = 9.5
    mask[0, 1, 2] = True
    s[0, 1, 2] = torch.tensor([0.0, 3.0])
    g[0, 1, 2] = 1.0
    # slot 2: has a box but mu = 0 -> excluded
    mask[0, 2, :] = True
    slot_valid = torch.tensor([[True, True, False], [True, True, True]])
    # sample 1: landmarks valid but no future box anywhere -> empty V_t
    return s_hat, g_hat, s, g, mask, slot_valid


def test_explicit_loss_by_hand():
    s_hat, g_hat, s, g, mask, valid = _hand_example()
    loss = explicit_loss(s_hat, g_hat, s, g, mask, valid, beta=0.5)
    assert loss.item() == pytest.approx((2.5 + 9.5) / 2)
    # semantic only / geometric only (the ablations)
    sem = explicit_loss(s_hat, None, s, None, mask, valid, beta=0.5, use_geometric=False)
    assert sem.item() == pytest.approx(((1 + 2) / 2 + 9) / 2)
    geo = explicit_loss(None, g_hat, None, g, mask, valid, beta=0.5, use_semantic=False)
    assert geo.item() == pytest.approx(((2 + 0) / 2 + 0.5) / 2)


def test_explicit_loss_mean_over_samples_with_valid_slots():
    s_hat, g_hat, s, g, mask, valid = _hand_example()
    # give sample 1 one valid slot with error 4 (one patch, ||s||^2 = 4, g = 0)
    mask[1, 0, 3] = True
    s[1, 0, 3] = torch.tensor([2.0, 0.0])
    g[1, 0, 3] = 0.0
    loss = explicit_loss(s_hat, g_hat, s, g, mask, valid, beta=0.5)
    assert loss.item() == pytest.approx((6.0 + 4.0) / 2)


def test_invalid_slots_get_zero_gradient_even_with_nan_targets():
    s_hat, g_hat, s, g, mask, valid = _hand_example()
    s[0, 2] = float("nan")  # an unused slot / patch may hold anything
    s[0, 0, 3] = float("nan")
    g[1] = float("inf")
    s_hat = (s_hat + torch.randn_like(s_hat)).requires_grad_()
    g_hat = (g_hat + torch.randn_like(g_hat)).requires_grad_()
    loss = explicit_loss(s_hat, g_hat, s, g, mask, valid, beta=0.5)
    assert torch.isfinite(loss)
    loss.backward()
    used = (mask & valid[..., None] & mask.any(-1, keepdim=True))
    used[1] = False
    for grad in (s_hat.grad, g_hat.grad):
        assert torch.isfinite(grad).all()
        assert torch.all(grad[~used] == 0)
        assert (grad[used].abs().sum(-1) > 0).all()


def test_normalisation_is_per_slot_not_per_patch():
    S, Np = 2, 8
    s_hat = torch.zeros(1, S, Np, 1)
    s = torch.zeros(1, S, Np, 1)
    mask = torch.zeros(1, S, Np, dtype=torch.bool)
    mask[0, 0, 0] = True  # slot 0: one patch, error 1
    s[0, 0, 0] = 1.0
    mask[0, 1, :] = True  # slot 1: eight patches, error 3 each
    s[0, 1, :] = math.sqrt(3.0)
    loss = explicit_loss(s_hat, None, s, None, mask, torch.ones(1, S, dtype=torch.bool), use_geometric=False)
    assert loss.item() == pytest.approx((1.0 + 3.0) / 2)  # per patch would give (1 + 24) / 9
    assert loss.item() != pytest.approx((1.0 + 8 * 3.0) / 9)


def test_empty_valid_set_gives_zero_with_graph():
    s_hat = torch.randn(2, 3, 4, 2, requires_grad=True)
    s = torch.randn(2, 3, 4, 2)
    mask = torch.zeros(2, 3, 4, dtype=torch.bool)
    loss = explicit_loss(s_hat, None, s, None, mask, torch.ones(2, 3, dtype=torch.bool), use_geometric=False)
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert torch.all(s_hat.grad == 0)


def test_explicit_loss_argument_errors():
    x = torch.zeros(1, 1, 2, 2)
    m = torch.ones(1, 1, 2, dtype=torch.bool)
    v = torch.ones(1, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="use_semantic or use_geometric"):
        explicit_loss(x, x, x, x, m, v, use_semantic=False, use_geometric=False)
    with pytest.raises(ValueError, match="g_hat"):
        explicit_loss(x, None, x, None, m, v)
    with pytest.raises(ValueError, match="shape"):
        explicit_loss(x, None, torch.zeros(1, 1, 2, 3), None, m, v, use_geometric=False)


EPISODES = torch.tensor([0, 0, 1, 2, 2])


def test_negative_mask_excludes_own_positive_and_own_episode():
    valid = torch.tensor([True, True, True, True, False])
    neg = infonce_negative_mask(EPISODES, valid)
    assert not neg.diagonal().any()
    same = EPISODES[:, None] == EPISODES[None, :]
    assert not neg[same].any()
    assert not neg[:, 4].any()  # an anchor without a positive is nobody's negative
    assert neg[0].tolist() == [False, False, True, True, False]
    assert neg[3].tolist() == [True, True, True, False, False]


def _reference_infonce(z, y, valid, episodes, cf, cf_valid, lam, use_cf):
    """Eq. (infonce) written as an explicit loop over anchors and their sets H^i."""
    losses = []
    for i in range(z.shape[0]):
        if not valid[i]:
            continue
        pos = F.cosine_similarity(z[i], y[i], dim=0) / lam
        logits = [pos]
        for j in range(z.shape[0]):
            if valid[j] and episodes[j] != episodes[i]:
                logits.append(F.cosine_similarity(z[i], y[j], dim=0) / lam)
        if use_cf:
            for k in range(cf.shape[1]):
                if cf_valid[i, k]:
                    logits.append(F.cosine_similarity(z[i], cf[i, k], dim=0) / lam)
        losses.append(torch.logsumexp(torch.stack(logits), 0) - pos)
    return torch.stack(losses).mean()


@pytest.mark.parametrize("use_cf", [False, True])
def test_infonce_matches_reference(use_cf):
    g = torch.Generator().manual_seed(1)
    B, K, d = 5, 3, 6
    z, y = torch.randn(B, d, generator=g), torch.randn(B, d, generator=g)
    cf = torch.randn(B, K, d, generator=g)
    valid = torch.tensor([True, True, False, True, True])
    cf_valid = torch.tensor([[1, 1, 0], [0, 0, 0], [1, 0, 0], [1, 1, 1], [0, 1, 0]], dtype=torch.bool)
    got = implicit_infonce(z, y, valid, EPISODES, cf, cf_valid, 0.07, use_cf)
    want = _reference_infonce(z, y, valid, EPISODES, cf, cf_valid, 0.07, use_cf)
    assert got.item() == pytest.approx(want.item(), rel=1e-5)


def test_identical_features_give_log_one_plus_negatives():
    B, K, d = 5, 3, 4
    z = torch.randn(B, d)
    feature = torch.randn(d)
    y = feature.expand(B, d).clone()
    cf = feature.expand(B, K, d).clone()
    cf_valid = torch.tensor([[1, 1, 0], [0, 0, 0], [1, 0, 0], [1, 1, 1], [0, 1, 0]], dtype=torch.bool)
    valid = torch.ones(B, dtype=torch.bool)
    cross = torch.tensor([3, 3, 4, 3, 3])  # batch size minus own episode
    phase1 = implicit_infonce(z, y, valid, EPISODES, cf, cf_valid, 0.1, use_counterfactual=False)
    assert phase1.item() == pytest.approx(torch.log1p(cross.float()).mean().item(), rel=1e-5)
    phase2 = implicit_infonce(z, y, valid, EPISODES, cf, cf_valid, 0.1, use_counterfactual=True)
    n_neg = cross + cf_valid.sum(1)
    assert phase2.item() == pytest.approx(torch.log1p(n_neg.float()).mean().item(), rel=1e-5)


def test_invalid_counterfactuals_are_never_admitted():
    g = torch.Generator().manual_seed(2)
    B, K, d = 5, 4, 6
    z = torch.randn(B, d, generator=g, requires_grad=True)
    y = torch.randn(B, d, generator=g)
    cf = torch.randn(B, K, d, generator=g)
    cf_valid = torch.zeros(B, K, dtype=torch.bool)
    cf_valid[0, 1] = cf_valid[3, 0] = True
    valid = torch.ones(B, dtype=torch.bool)
    clean = implicit_infonce(z, y, valid, EPISODES, cf, cf_valid, 0.07, True)
    poisoned = cf.clone()
    poisoned[~cf_valid] = float("nan")  # e.g. pre-divergence frames the loader marked invalid
    got = implicit_infonce(z, y, valid, EPISODES, poisoned, cf_valid, 0.07, True)
    assert got.item() == pytest.approx(clean.item(), rel=1e-6)
    got.backward()
    assert torch.isfinite(z.grad).all()
    hard = poisoned.clone()
    hard[3, 0] = y[3]  # a valid counterfactual identical to the positive: it must count
    aligned = y.clone()  # anchors aligned with their positives, so one more negative shows
    cross_only = implicit_infonce(aligned, y, valid, EPISODES, None, None, 0.07, False)
    with_hard = implicit_infonce(aligned, y, valid, EPISODES, hard, cf_valid, 0.07, True)
    assert with_hard.item() - cross_only.item() > 1e-3


def test_no_positive_gives_zero_with_graph():
    z = torch.randn(3, 4, requires_grad=True)
    loss = implicit_infonce(z, torch.randn(3, 4), torch.zeros(3, dtype=torch.bool), torch.arange(3),
                            None, None, 0.07, False)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.all(z.grad == 0)


def test_mean_reduction_divides_each_term_by_its_width():
    s_hat, g_hat, s, g, mask, valid = _hand_example()
    # slot 0: (1/2 + 0.5*4/1, 2/2 + 0) / 2 = (2.5 + 1) / 2 = 1.75; slot 1: 9/2 + 0.5 = 5.0
    loss = explicit_loss(s_hat, g_hat, s, g, mask, valid, beta=0.5, reduction="mean")
    assert loss.item() == pytest.approx((1.75 + 5.0) / 2)
    with pytest.raises(ValueError, match="reduction"):
        explicit_loss(s_hat, g_hat, s, g, mask, valid, reduction="max")
