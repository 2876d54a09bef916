"""SGAD decodes the patches of the future landmark box only ("within the future landmark box,
SGAD predicts s_hat_{j,p}"): its queries are exactly B_{t+, j}, a slot's prediction does not
depend on the other slots decoded with it (padding is masked), and an empty box stays finite."""

from __future__ import annotations

import torch

from finevln.fine.sgad import SGAD


def _sgad() -> SGAD:
    torch.manual_seed(0)
    return SGAD(hidden=16, semantic_dim=6, geometric_dim=3, grid_hw=(4, 4), width=16, depth=2, heads=2,
                num_freqs=2).eval()


def _boxes(n: int) -> torch.Tensor:
    return torch.tensor([[0.1, 0.1, 0.6, 0.5]]).expand(n, 4)


def test_queries_are_the_box_patches_in_patch_order():
    sgad = _sgad()
    mask = torch.zeros(3, 16, dtype=torch.bool)
    mask[0, [1, 5, 6]] = True
    mask[1, [0, 2, 3, 9, 15]] = True
    mask[2, 7] = True
    s, g, index, valid = sgad(torch.randn(3, 16), _boxes(3), mask)
    assert s.shape == (3, 5, 6) and g.shape == (3, 5, 3) and index.shape == valid.shape == (3, 5)
    assert valid.sum(-1).tolist() == [3, 5, 1]
    assert index[0, :3].tolist() == [1, 5, 6] and index[1].tolist() == [0, 2, 3, 9, 15] and index[2, 0].item() == 7
    assert torch.equal(torch.gather(mask, 1, index), valid)


def test_a_slot_decodes_the_same_alone_and_padded_in_a_batch():
    sgad = _sgad()
    tokens = torch.randn(2, 16)
    mask = torch.zeros(2, 16, dtype=torch.bool)
    mask[0, [4, 5]] = True
    mask[1, :9] = True  # a larger box pads slot 0 to 9 queries
    s_b, g_b, _, valid = sgad(tokens, _boxes(2), mask)
    s_1, g_1, _, _ = sgad(tokens[:1], _boxes(1), mask[:1])
    assert torch.allclose(s_b[0, valid[0]], s_1[0], atol=1e-5)
    assert torch.allclose(g_b[0, valid[0]], g_1[0], atol=1e-5)


def test_an_empty_box_gives_finite_invalid_predictions():
    sgad = _sgad()
    mask = torch.zeros(2, 16, dtype=torch.bool)
    mask[1, 3] = True
    s, g, _, valid = sgad(torch.randn(2, 16), _boxes(2), mask)
    assert not valid[0].any() and torch.isfinite(s).all() and torch.isfinite(g).all()
