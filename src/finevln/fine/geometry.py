"""Boxes and patch grids: the sinusoidal encoding PE(B) used by the location token l_t and
by SGAD's spatial conditioning, and the patch boxes of the f_enc grid. The patch set B_{t+, j}
of a box is ``finevln.core.regions.box_patch_mask`` (one rule, shared with preparation).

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
