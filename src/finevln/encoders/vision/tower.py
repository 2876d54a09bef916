"""The frozen vision tower of the embedded default: a small conv-stem ViT.

It plays two roles, as the backbone's own encoder does in the paper: the policy's visual
encoder (its patch features X_t = f_enc(o_t) are projected into the language model as V_t),
and the semantic teacher f_enc whose features at o_{t+} are the targets s_{j,p} of Eq. (lexp)
and the pooled positives y_{t+} of Eq. (implicit_positive). It is pretrained once on random
views of the training houses (``finevln.encoders.vision.pretrain``) and then frozen.

Input: RGB uint8 ``(N, H, W, 3)``. Output: ``(N, Np, Df)`` features, Np = grid * grid patches
in row-major order (patch p covers rows ``(p // grid) * H / grid ...``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated, ClassVar
from pathlib import Path

import numpy as np
import torch
from torch import nn

from finevln.core.config import PosFloat, PosInt, Range, Rule, from_dict, to_dict
from finevln.core.errors import IntegrityError
from finevln.core.io import file_mismatch

# Fixed input normalisation: frames are rendered, not photographed, so dataset statistics
# would only tie the tower to one split.
PIXEL_MEAN = 0.5
PIXEL_STD = 0.25


@dataclass(frozen=True)
class VisionTowerConfig:
    image_size: PosInt = 96  # square input side in pixels (frames are resized if they differ)
    grid: PosInt = 8  # patch grid side: Np = grid * grid
    width: int = 128  # Df, transformer width = feature width
    depth: PosInt = 4  # transformer encoder layers
    heads: int = 4
    mlp_ratio: PosFloat = 2.0
    stem_channels: tuple[int, int] = (32, 64)  # two stride-2 convs before the patchifying conv
    num_classes: Annotated[int, Range(ge=2)] = 16  # semantic classes of the pretraining head (the env's class table)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("image_size", lambda c: c.image_size % (4 * c.grid) == 0,
             lambda c: f"{c.image_size} must be a multiple of 4 * grid = {4 * c.grid} (two stride-2 stem convs, "
                       "then one patchifying conv)"),
        Rule("width", lambda c: c.width % c.heads == 0, "{width} is not divisible by vision.heads={heads}"),
    )

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid


class VisionTower(nn.Module):
    """Conv stem (two stride-2 3x3 convs, then a patchifying conv) + pre-norm ViT encoder,
    with the pretraining heads (per-patch semantic class logits, per-patch log depth)."""

    def __init__(self, cfg: VisionTowerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.identity = "vision-tower@untrained"  # set from the metadata when loaded
        c1, c2 = cfg.stem_channels
        k = cfg.image_size // (4 * cfg.grid)
        self.stem = nn.Sequential(
            nn.Conv2d(3, c1, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(c2, cfg.width, k, stride=k),
        )
        self.pos = nn.Parameter(torch.zeros(1, cfg.num_patches, cfg.width))
        nn.init.trunc_normal_(self.pos, std=0.02)
        layer = nn.TransformerEncoderLayer(
            cfg.width, cfg.heads, int(cfg.width * cfg.mlp_ratio), dropout=0.0,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.width)
        # Pretraining heads (unused once frozen, kept so the cached file is self-describing).
        self.semantic_head = nn.Linear(cfg.width, cfg.num_classes)
        self.depth_head = nn.Linear(cfg.width, 1)

    @property
    def feature_dim(self) -> int:
        return self.cfg.width

    @property
    def dim(self) -> int:  # the width SemanticTeacher adapters look for
        return self.cfg.width

    @property
    def grid_hw(self) -> tuple[int, int]:
        return (self.cfg.grid, self.cfg.grid)

    @property
    def num_patches(self) -> int:
        return self.cfg.num_patches

    def preprocess(self, rgb: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 ``(N, H, W, 3)`` -> normalised float ``(N, 3, S, S)`` on the tower's device."""
        x = torch.as_tensor(np.asarray(rgb) if not isinstance(rgb, torch.Tensor) else rgb)
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"vision tower expects RGB (N, H, W, 3), got shape {tuple(x.shape)}")
        if x.dtype != torch.uint8:
            raise ValueError(f"vision tower expects uint8 RGB, got {x.dtype}")
        device = self.pos.device
        x = x.to(device).permute(0, 3, 1, 2).float().div_(255.0)
        s = self.cfg.image_size
        if x.shape[-2:] != (s, s):
            x = nn.functional.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        return (x - PIXEL_MEAN) / PIXEL_STD

    def forward_features(self, pixels: torch.Tensor) -> torch.Tensor:
        """Normalised pixels ``(N, 3, S, S)`` -> patch features ``(N, Np, Df)``."""
        x = self.stem(pixels).flatten(2).transpose(1, 2)  # (N, Np, Df), row-major patches
        return self.norm(self.encoder(x + self.pos))

    def heads(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pretraining predictions: class logits ``(N, Np, C)``, log depth ``(N, Np)``."""
        return self.semantic_head(features), self.depth_head(features).squeeze(-1)

    @torch.no_grad()
    def encode(self, rgb: np.ndarray | torch.Tensor, batch_size: int = 64) -> torch.Tensor:
        """f_enc: uint8 RGB ``(N, H, W, 3)`` -> float32 ``(N, Np, Df)`` on the CPU, frozen, eval."""
        was_training = self.training
        self.eval()
        n = len(rgb)
        out = []
        for start in range(0, n, batch_size):
            out.append(self.forward_features(self.preprocess(rgb[start : start + batch_size])).float().cpu())
        self.train(was_training)
        if not out:
            return torch.zeros(0, self.num_patches, self.feature_dim)
        return torch.cat(out, 0)


TOWER_WEIGHTS = "tower.safetensors"
TOWER_META = "tower.json"


def load_vision_tower(directory: str | Path, device: str | torch.device = "cpu") -> VisionTower:
    """Load a pretrained tower written by ``finevln pretrain-vision``; frozen, eval mode. The
    weights must match the SHA-256 in ``tower.json`` (hashed once per process), else
    ``IntegrityError`` naming the file."""
    from safetensors.torch import load_file

    directory = Path(directory)
    meta_path, weights = directory / TOWER_META, directory / TOWER_WEIGHTS
    for p in (meta_path, weights):
        if not p.is_file():
            raise FileNotFoundError(
                f"{p}: missing; run `finevln pretrain-vision --data DATA_DIR` to build the vision tower"
            )
    meta = json.loads(meta_path.read_text())
    if "tower" not in meta:
        raise ValueError(f"{meta_path}: no 'tower' section (not written by finevln pretrain-vision)")
    problem = file_mismatch(weights, {"sha256": meta.get("weights_sha256")}, TOWER_META)
    if problem:
        raise IntegrityError(f"{weights}: {problem}; rebuild the tower with `finevln pretrain-vision --data DATA_DIR "
                             f"--out {directory} --force`")
    cfg = from_dict(VisionTowerConfig, meta["tower"], "tower")
    tower = VisionTower(cfg)
    state = load_file(str(weights))
    missing, unexpected = tower.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{weights}: does not match {meta_path} (missing {missing}, unexpected {unexpected})")
    tower.requires_grad_(False)
    tower.identity = f"vision-tower@{meta.get('data_hash', '?')}:{str(meta.get('weights_sha256', '?'))[:12]}"
    return tower.to(device).eval()


def tower_identity(directory: str | Path) -> str:
    """The data hash + weights hash recorded next to a cached tower (for manifests/configs)."""
    meta = json.loads((Path(directory) / TOWER_META).read_text())
    return f"{meta.get('data_hash', '?')}:{meta.get('weights_sha256', '?')[:12]}"


def tower_config_dict(cfg: VisionTowerConfig) -> dict:
    return to_dict(cfg)
