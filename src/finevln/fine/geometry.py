"""Boxes and patch grids: the sinusoidal encoding PE(B) used by the location token l_t and
by SGAD's spatial conditioning, and the patch sets B_{t+, j} of a box on the f_enc grid.

Conventions: boxes are normalised ``xyxy`` in [0, 1] (x right, y down, image frame); the
patch grid is ``(grid_h, grid_w)`` and patch ``p = row * grid_w + col`` (row-major, the
order a ViT flattens its patches in).
"""

from __future__ import annotations

import math

import torch


def box_encoding_dim(num_freqs: int) -> int:
    """Width of ``sinusoidal_box_encoding``: 4 coordinates x (sin, cos) x num_freqs."""
    return 8 * num_freqs


def sinusoidal_box_encoding(boxes: torch.Tensor, num_freqs: int) -> torch.Tensor:
    """PE(B): (..., 4) normalised xyxy -> (..., 8 * num_freqs).

    Frequencies 2^k * pi, k = 0..F-1 (the NeRF encoding), so the coarsest band has one
    half-period over the image and nearby boxes get nearby codes.
    """
    if boxes.shape[-1] != 4:
        raise ValueError(f"boxes must end in 4 coordinates (xyxy), got shape {tuple(boxes.shape)}")
    freqs = (2.0 ** torch.arange(num_freqs, device=boxes.device, dtype=boxes.dtype)) * math.pi
    angles = boxes.unsqueeze(-1) * freqs  # (..., 4, F)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


def patch_boxes(grid_hw: tuple[int, int], device=None, dtype=torch.float32) -> torch.Tensor:
    """The normalised xyxy box of every patch of the grid: (grid_h * grid_w, 4), row-major."""
    grid_h, grid_w = grid_hw
    if grid_h < 1 or grid_w < 1:
        raise ValueError(f"grid_hw must be two positive sizes, got {grid_hw}")
    rows = torch.arange(grid_h, device=device, dtype=dtype)
    cols = torch.arange(grid_w, device=device, dtype=dtype)
    r, c = torch.meshgrid(rows, cols, indexing="ij")
    return torch.stack(
        [c / grid_w, r / grid_h, (c + 1) / grid_w, (r + 1) / grid_h], dim=-1
    ).reshape(-1, 4)


def boxes_to_patch_mask(
    boxes: torch.Tensor, valid: torch.Tensor, grid_hw: tuple[int, int]
) -> torch.Tensor:
    """B_{t+, j}: which patches a box covers. (..., 4), (...) bool -> (..., Np) bool.

    A patch is covered when its centre lies inside the box; a valid box too small to contain
    any centre still covers the one patch holding its own centre, so a detected landmark
    never yields an empty set. Invalid boxes cover nothing.
    """
    grid_h, grid_w = grid_hw
    pb = patch_boxes(grid_hw, device=boxes.device, dtype=boxes.dtype)
    cx = (pb[:, 0] + pb[:, 2]) / 2
    cy = (pb[:, 1] + pb[:, 3]) / 2
    b = boxes.unsqueeze(-2)  # (..., 1, 4)
    inside = (cx >= b[..., 0]) & (cx <= b[..., 2]) & (cy >= b[..., 1]) & (cy <= b[..., 3])
    centre_x = ((boxes[..., 0] + boxes[..., 2]) / 2).clamp(0, 1 - 1e-6)
    centre_y = ((boxes[..., 1] + boxes[..., 3]) / 2).clamp(0, 1 - 1e-6)
    own = (centre_y * grid_h).long() * grid_w + (centre_x * grid_w).long()  # (...)
    own_mask = torch.nn.functional.one_hot(own, grid_h * grid_w).bool()
    return (inside | own_mask) & valid.unsqueeze(-1)
