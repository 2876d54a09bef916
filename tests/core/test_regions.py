"""The paper's region quantities (finevln.core.regions), each one function that preparation and
training share."""

import math

import numpy as np
import pytest
import torch

from finevln.core.regions import box_patch_mask, pool_region, post_divergence_frames
from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions
from finevln.prepare.targets import box_patches, pool_patches


def test_box_patch_mask_area_coverage_rule():
    grid = (2, 3)  # patches are 1/3 wide, 1/2 high
    m = box_patch_mask(torch.tensor([[0.0, 0.0, 0.6, 0.4]]), torch.tensor([True]), grid)
    # patch 0 fully covered (0.8 of its area), patch 1: (0.6 - 1/3) * 0.4 / (1/6) = 0.64
    assert m.tolist() == [[True, True, False, False, False, False]]
    thin = box_patch_mask(torch.tensor([0.0, 0.0, 0.05, 1.0]), None, grid)  # 15% of patches 0 and 3
    assert thin.tolist() == [True, False, False, False, False, False]  # never empty: the most overlapped
    assert box_patch_mask(torch.tensor([0.0, 0.0, 0.05, 1.0]), None, grid, min_coverage=0.1).tolist() == \
        [True, False, False, True, False, False]
    assert not box_patch_mask(torch.tensor([0.5, 0.5, 0.5, 0.9]), None, grid).any()  # empty box
    assert not box_patch_mask(torch.rand(4, 4), torch.zeros(4, dtype=torch.bool), grid).any()  # invalid
    assert box_patch_mask(torch.zeros(3, 2, 4), None, grid).shape == (3, 2, 6)
    with pytest.raises(ValueError, match="xyxy"):
        box_patch_mask(torch.rand(2, 3), None, grid)


def test_pixel_and_normalised_boxes_give_the_same_set():
    rng = np.random.default_rng(0)
    hw, grid = (96, 128), (8, 8)
    lo = rng.integers(0, 90, (200, 2))
    px = np.concatenate([lo, lo + rng.integers(0, 40, (200, 2))], 1).astype(np.float64)[:, [1, 0, 3, 2]]
    norm = torch.from_numpy(np.clip(px, 0, [hw[1], hw[0]] * 2) / np.array([hw[1], hw[0]] * 2))
    assert np.array_equal(box_patches(px, hw, grid, 0.25), box_patch_mask(norm, None, grid, 0.25).numpy())
    # an exact quarter of a patch (12 x 16 px patches: 3 px of 12 rows, all 16 columns) counts
    quarter = np.array([0, 0, 16, 3.0])
    assert box_patches(quarter, hw, grid, 0.25)[0] and box_patches(quarter, hw, grid, 0.25).sum() == 1


def test_pool_region_is_the_masked_mean_in_float32():
    f = torch.arange(12.0).view(1, 4, 3)
    m = torch.tensor([[True, False, True, False]])
    assert torch.equal(pool_region(f, m), torch.tensor([[3.0, 4.0, 5.0]]))
    assert torch.equal(pool_region(f, torch.zeros(1, 4, dtype=torch.bool)), torch.zeros(1, 3))
    assert pool_region(f.half(), m).dtype == torch.float32
    assert np.array_equal(pool_patches(f.numpy(), m.numpy()), pool_region(f, m).numpy())


def test_post_divergence_frames_follow_the_paper():
    assert list(post_divergence_frames(5, 10, 2)) == [15]  # H = 10, k = 2: t_div = t + 9, keep t~ > t_div
    for t in range(0, 30, 7):
        for n in (0, 1, 4, 10):
            for flipped in range(n + 2):
                frames = list(post_divergence_frames(t, n, flipped))
                t_div = t + n - min(flipped, n) + 1
                assert all(max(t, t_div) < f <= t + n for f in frames)
                assert len(frames) == max(0, min(flipped, n) - 1)
    assert list(post_divergence_frames(3, 10, 0)) == []
    with pytest.raises(ValueError):
        post_divergence_frames(0, -1, 2)


def test_the_pipeline_rolls_out_exactly_the_post_divergence_frames():
    """counterfactual_actions' keep_from: action i of the sequence produces frame t + i + 1, and
    the kept ones are post_divergence_frames (t+10 only at H = 10, k = 2)."""
    cfg = CounterfactualConfig()
    actions = np.array([1] * 30 + [0])
    for t in (0, 12, 25, 29):
        seq, keep_from = counterfactual_actions(actions, t, cfg)
        n = len(seq)
        produced = [t + i + 1 for i in range(keep_from, n)]
        assert produced == list(post_divergence_frames(t, n, min(cfg.num_flipped, n)))
    seq, keep_from = counterfactual_actions(actions, 0, cfg)
    assert [0 + i + 1 for i in range(keep_from, len(seq))] == [10]
    assert math.isclose(len(seq), cfg.horizon)
