"""The paper's region quantities, one function each, used by preparation and training alike
(bottom layer: preparation computes the targets with them, FINE's modules and the online
target provider read the same sets).

Conventions: boxes are ``xyxy`` normalised to [0, 1] (x right, y down, image frame); the patch
grid is ``(grid_h, grid_w)`` and patch ``p = row * grid_w + col`` (row-major, the order a ViT
flattens its patches in).

- ``box_patch_mask``: B_{t+, j}, the patches of the f_enc grid a landmark box covers
  (Eq. lexp's patch set, SGAD's conditioning, the region pooled for y).
- ``pool_region``: Pool(f | B), Eq. (implicit_positive).
- ``post_divergence_frames``: the rollout frames kept as counterfactual negatives, Eq. (negatives).
"""

from __future__ import annotations

import torch


def box_patch_mask(boxes: torch.Tensor, valid: torch.Tensor | None, grid_hw: tuple[int, int],
                   min_coverage: float = 0.25) -> torch.Tensor:
    """B_{t+, j}: which patches a box covers. ``boxes (..., 4)`` normalised xyxy, ``valid (...)``
    bool or None (= all valid) -> ``(..., Np)`` bool.

    The rule (the paper says only "the patches inside the box"): a patch counts when the box
    covers at least ``min_coverage`` of its area, and a non-empty box always gets at least the
    patch it overlaps most, so a detected landmark never yields an empty set. We chose area
    coverage over "the patch centre lies in the box" because it is symmetric in the box edges
    and degrades gracefully for boxes thinner than a patch; ``min_coverage`` is
    ``prepare.targets.min_patch_coverage`` (default 0.25). Empty and invalid boxes cover
    nothing. Computed in float64 so that a coverage exactly at the threshold is decided the same
    way whether the box came in pixels or normalised.
    """
    grid_h, grid_w = grid_hw
    if grid_h < 1 or grid_w < 1:
        raise ValueError(f"grid_hw must be two positive sizes, got {grid_hw}")
    if boxes.shape[-1] != 4:
        raise ValueError(f"boxes must end in 4 coordinates (xyxy), got shape {tuple(boxes.shape)}")
    lead = boxes.shape[:-1]
    b = boxes.reshape(-1, 4).to(torch.float64).clamp(0.0, 1.0)
    ys = torch.arange(grid_h + 1, dtype=torch.float64, device=b.device) / grid_h
    xs = torch.arange(grid_w + 1, dtype=torch.float64, device=b.device) / grid_w
    ov_x = (torch.minimum(b[:, 2:3], xs[None, 1:]) - torch.maximum(b[:, 0:1], xs[None, :-1])).clamp(min=0)
    ov_y = (torch.minimum(b[:, 3:4], ys[None, 1:]) - torch.maximum(b[:, 1:2], ys[None, :-1])).clamp(min=0)
    inter = (ov_y[:, :, None] * ov_x[:, None, :]).reshape(len(b), grid_h * grid_w)  # (N, Np)
    coverage = inter * (grid_h * grid_w)
    mask = coverage >= min_coverage - 1e-9
    nonempty = ((b[:, 2] - b[:, 0]) > 0) & ((b[:, 3] - b[:, 1]) > 0)
    need_one = nonempty & ~mask.any(dim=1)
    if bool(need_one.any()):
        rows = torch.nonzero(need_one).squeeze(1)
        mask[rows, inter[rows].argmax(dim=1)] = True
    mask &= nonempty[:, None]
    mask = mask.reshape(*lead, grid_h * grid_w)
    if valid is not None:
        mask &= valid.to(torch.bool).unsqueeze(-1)
    return mask


def pool_region(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Pool(f | B): the mean of ``features (..., Np, D)`` over the patches of ``mask (..., Np)``,
    computed in float32 at least (whatever the storage dtype); an empty region pools to zeros
    (callers mark it invalid)."""
    dtype = torch.promote_types(features.dtype, torch.float32)
    f = features.to(dtype)
    w = mask.to(dtype)
    return torch.einsum("...p,...pd->...d", w, f) / w.sum(-1, keepdim=True).clamp_min(1.0)


def post_divergence_frames(t: int, num_actions: int, num_flipped: int) -> range:
    """Eq. (negatives): the rollout frames kept as same-scene counterfactual negatives.

    The world model rolls out ``num_actions`` = n <= H steps from o_t (frames t+1 .. t+n; near
    the end of an episode n < H) with the last f = min(k, n) actions heading-flipped. The
    prefix matches the demonstration up to t_div = t + n - f + 1 (the paper's t + H - k + 1 at
    n = H), and only frames t~ > max(t, t_div) are kept: t+10 alone at H = 10, k = 2. Frames up
    to t_div are near-copies of the demonstrated future (the positive) and must not be
    negatives.
    """
    if num_actions < 0 or num_flipped < 0:
        raise ValueError(f"need num_actions >= 0 and num_flipped >= 0, got {num_actions}, {num_flipped}")
    f = min(num_flipped, num_actions)
    t_div = t + num_actions - f + 1
    return range(max(t, t_div) + 1, t + num_actions + 1)
