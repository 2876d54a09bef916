"""VILA's ``mlp_downsample`` projector, weight for weight: the same modules under the same names
(``layers.1`` LayerNorm(4 Dv), ``layers.2`` Linear(4 Dv -> H), ``layers.3`` GELU, ``layers.4``
Linear(H -> H)), so the ``mm_projector/model.safetensors`` VILA saves loads with ``strict=True``.

Source: NaVILA's ``llava/model/multimodal_projector/base_projector.py`` (mateoguaman/NaVILA,
the VILA fork NaVILA trains with). Its ``DownSampleBlock`` pads an odd grid with a row / column of
zeros (SigLIP-so400m at 384 px: 27 x 27 -> 28 x 28), concatenates 2 x 2 neighbouring patches
(channel order: row r, col c; r, c + 1; r + 1, c; r + 1, c + 1) and lays the merged tokens out
column-pair major (token (a, b) at index a * (gh / 2) + b for column pair a, row pair b: the
sequence order the LM was trained on). Later NVlabs/VILA releases add a final permute that makes
the order row-major; NaVILA's checkpoints were trained without it, so it is not applied here.
"""

from __future__ import annotations

import torch
from torch import nn


class DownSampleBlock(nn.Module):
    """(N, gh * gw, C) row-major patches of a square grid -> (N, ceil(gh/2) * ceil(gw/2), 4 C)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        side = int(round(x.shape[1] ** 0.5))
        if side * side != x.shape[1]:
            raise ValueError(f"mlp_downsample reads a square patch grid; got {x.shape[1]} patches")
        x = x.reshape(x.shape[0], side, side, -1)
        return flat_square(x).reshape(x.shape[0], -1, 4 * x.shape[-1])


def flat_square(x: torch.Tensor) -> torch.Tensor:
    """VILA's ``DownSampleBlock.flat_square`` (dims named as there: (n, w, h, c) = (N, rows, cols, C)); the
    input made contiguous first (as later VILA releases do), which changes no value."""
    x = x.contiguous()
    n, w, h, c = x.size()
    if w % 2 == 1:
        x = torch.cat([x, torch.zeros((n, 1, h, c), dtype=x.dtype, device=x.device)], dim=1).contiguous()
        n, w, h, c = x.size()
    if h % 2 == 1:
        x = torch.cat([x, torch.zeros((n, w, 1, c), dtype=x.dtype, device=x.device)], dim=2).contiguous()
        n, w, h, c = x.size()
    x = x.view(n, w, h // 2, c * 2)
    x = x.permute(0, 2, 1, 3).contiguous()
    return x.view(n, h // 2, w // 2, c * 4)


class MlpDownsampleProjector(nn.Module):
    """``mm_projector_type: mlp_downsample``: DownSampleBlock, LayerNorm, Linear, GELU, Linear.
    V_t = this module over f_enc(o_t) (through the tuned vision layers, if any)."""

    def __init__(self, vision_width: int, hidden_size: int) -> None:
        super().__init__()
        self.vision_width, self.hidden_size = int(vision_width), int(hidden_size)
        self.layers = nn.Sequential(
            DownSampleBlock(),
            nn.LayerNorm(vision_width * 4),
            nn.Linear(vision_width * 4, hidden_size),
            nn.GELU(),
            nn.Linear(hidden_size, hidden_size),
        )

    @staticmethod
    def tokens_per_frame(grid_hw: tuple[int, int]) -> int:
        return ((grid_hw[0] + 1) // 2) * ((grid_hw[1] + 1) // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)
