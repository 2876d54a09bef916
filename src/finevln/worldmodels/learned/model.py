"""The network of the learned world model: an action-conditioned next-frame predictor.

Given the last ``context`` frames (o_{t-c+1} .. o_t) and the next action a_t, it predicts
o_{t+1}; rolled out autoregressively (each prediction becomes the newest context frame) it
gives the H-step counterfactual rollouts of FINE.

Architecture (small enough to train on 2 CPU cores in minutes):

* The context frames are downsampled by ``work_scale`` (96 -> 24 at the default) and run
  through a U-Net (stride-2 conv encoder, conv decoder with skips) whose every level is
  FiLM-conditioned on a learned embedding of the action (and of the previous action, which
  disambiguates the short history).
* The decoder predicts, at the working resolution, a backward flow field (where each output
  pixel comes from in o_t), a blend mask and new RGB content. Flow and mask are upsampled to
  the full resolution and the prediction is ``mask * warp(o_t, flow) + (1 - mask) * content``:
  turns (a horizontal shift of the view) and forward steps (a zoom) become warps of the full
  resolution frame, which keep it sharp; only newly revealed regions are generated.
* At initialisation flow = 0 and mask ~ 1, i.e. the model starts as copy-the-last-frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

import torch
from torch import nn
from torch.nn import functional as F

from finevln.core.config import NonEmpty, PosInt, Range, Rule


@dataclass(frozen=True)
class WorldModelNetConfig:
    image_hw: tuple[int, int] = (96, 96)  # the policy's frames (the embedded default)
    num_actions: Annotated[int, Range(ge=2)] = 4  # VLN-CE discrete: STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
    context: PosInt = 2  # frames of history, o_{t-c+1} .. o_t
    work_scale: PosInt = 4  # the U-Net runs at image_hw / work_scale (24 x 24 for 96 x 96 frames)
    channels: Annotated[tuple[int, ...], NonEmpty()] = (24, 48, 64)  # per U-Net level (level 0 at the working resolution)
    action_dim: int = 32
    max_flow: float = 0.5  # flow bound, a fraction of the image side (tanh)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("image_hw", lambda c: not (c.image_hw[0] % _divisor(c) or c.image_hw[1] % _divisor(c)),
             lambda c: f"{list(c.image_hw)} must be divisible by work_scale * 2^(levels - 1) = {_divisor(c)}"),
    )


def _divisor(cfg: WorldModelNetConfig) -> int:
    return cfg.work_scale * 2 ** (len(cfg.channels) - 1)


def _groups(c: int) -> int:
    return next(g for g in (8, 4, 2, 1) if c % g == 0)


class FiLMBlock(nn.Module):
    """conv -> GroupNorm -> FiLM(action) -> GELU, twice."""

    def __init__(self, cin: int, cout: int, cond: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        self.norm1, self.norm2 = nn.GroupNorm(_groups(cout), cout), nn.GroupNorm(_groups(cout), cout)
        self.film = nn.Linear(cond, 4 * cout)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        g1, b1, g2, b2 = self.film(cond)[:, :, None, None].chunk(4, 1)
        x = F.gelu(self.norm1(self.conv1(x)) * (1 + g1) + b1)
        return F.gelu(self.norm2(self.conv2(x)) * (1 + g2) + b2)


class NextFrameNet(nn.Module):
    """(context frames, previous action, action) -> next frame, all in [0, 1] floats."""

    def __init__(self, cfg: WorldModelNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        cond = cfg.action_dim
        self.action = nn.Embedding(cfg.num_actions, cond)
        self.prev_action = nn.Embedding(cfg.num_actions + 1, cond)  # index num_actions: none (t = 0)
        ch = cfg.channels
        self.down = nn.ModuleList()
        cin = 3 * cfg.context
        for i, c in enumerate(ch):
            self.down.append(FiLMBlock(cin, c, cond, stride=1 if i == 0 else 2))
            cin = c
        self.up = nn.ModuleList()
        for i in range(len(ch) - 2, -1, -1):
            self.up.append(FiLMBlock(ch[i + 1] + ch[i], ch[i], cond))
        self.head = nn.Conv2d(ch[0], 2 + 1 + 3, 3, padding=1)  # flow (2), mask logit (1), content (3)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[2] = 4.0  # mask ~ 0.98: start as copy-the-last-frame

    def forward(self, frames: torch.Tensor, prev_action: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """frames ``(B, c, 3, H, W)`` in [0, 1] (oldest first), actions ``(B,)`` -> ``(B, 3, H, W)``."""
        b, c, _, h, w = frames.shape
        last = frames[:, -1]
        cond = F.gelu(self.action(action) + self.prev_action(prev_action))
        x = frames.reshape(b, c * 3, h, w)
        s = self.cfg.work_scale
        if s > 1:
            x = F.avg_pool2d(x, s)
        x = x * 2 - 1
        skips = []
        for blk in self.down:
            x = blk(x, cond)
            skips.append(x)
        for blk, skip in zip(self.up, reversed(skips[:-1])):
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = blk(torch.cat([x, skip], 1), cond)
        out = self.head(x)
        if s > 1:
            out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
        flow = torch.tanh(out[:, :2]) * (2 * self.cfg.max_flow)  # normalised grid units ([-1, 1] spans the image)
        mask = torch.sigmoid(out[:, 2:3])
        content = torch.sigmoid(out[:, 3:])
        ys = torch.linspace(-1, 1, h, device=frames.device)
        xs = torch.linspace(-1, 1, w, device=frames.device)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([gx, gy], -1)[None] + flow.permute(0, 2, 3, 1)
        warped = F.grid_sample(last, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return mask * warped + (1 - mask) * content

    @torch.no_grad()
    def rollout(self, context: torch.Tensor, prev_action: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Autoregressive: context ``(B, c, 3, H, W)``, actions ``(B, n)`` -> ``(B, n, 3, H, W)``."""
        frames, prev, out = context, prev_action, []
        for i in range(actions.shape[1]):
            nxt = self.forward(frames, prev, actions[:, i])
            out.append(nxt)
            frames = torch.cat([frames[:, 1:], nxt[:, None]], 1)
            prev = actions[:, i]
        return torch.stack(out, 1) if out else context[:, :0]
