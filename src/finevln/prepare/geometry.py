"""Geometric teachers f_geo: per-patch, viewpoint-dependent 3-D features g of the future
landmark region (the geometric half of the SGAD targets, Sec. "Semantic--geometric future
supervision"; the paper uses frozen VGGT, Sec. "Implementation Details").

``GeometryTeacher.patch_features(rgb, depth, intrinsics, grid_hw)`` -> ``(N, gh*gw, dim)``
float32, patches in row-major order (patch ``r * gw + c`` covers rows ``r`` and columns ``c``
of the grid), the order of the backbone's patch tokens.

* ``"depth"``: ``DepthGeometryTeacher``, the embedded default: exact features computed from
  the simulator's metric depth and pinhole intrinsics (no learned weights, deterministic).
* ``"vggt"``: ``VGGTGeometryTeacher``, an adapter for the real frozen VGGT aggregator when the
  ``vggt`` package and a local checkpoint are available (not on PyPI).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Protocol, runtime_checkable

import numpy as np

from finevln.core.config import ConfigError, OneOf, PosFloat, PosInt, Range


@runtime_checkable
class GeometryTeacher(Protocol):
    name: str

    @property
    def dim(self) -> int: ...

    @property
    def identity(self) -> str:
        """Stable string for the prepared store's manifest."""

    def patch_features(
        self,
        rgb: np.ndarray,  # (N, H, W, 3) uint8
        depth: np.ndarray,  # (N, H, W) float32 metric z-depth
        intrinsics: np.ndarray,  # (3, 3) pinhole K, or (N, 3, 3)
        grid_hw: tuple[int, int],
    ) -> np.ndarray:  # (N, gh*gw, dim) float32
        ...


def _check_inputs(rgb, depth, intrinsics, grid_hw) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    depth = np.asarray(depth)
    if depth.ndim != 3:
        raise ValueError(f"depth must be (N, H, W) metres, got shape {depth.shape}")
    n, h, w = depth.shape
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, h, w, 3):
            raise ValueError(f"rgb must be (N, H, W, 3) = {(n, h, w, 3)} to match depth, got {rgb.shape}")
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.broadcast_to(k, (n, 3, 3))
    if k.shape != (n, 3, 3):
        raise ValueError(f"intrinsics must be (3, 3) or (N, 3, 3) with N={n}, got {k.shape}")
    if np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0):
        raise ValueError("intrinsics: focal lengths fx = K[0,0] and fy = K[1,1] must be positive")
    gh, gw = (int(v) for v in grid_hw)
    if not (1 <= gh <= h and 1 <= gw <= w):
        raise ValueError(f"grid_hw={grid_hw} must satisfy 1 <= gh <= H={h} and 1 <= gw <= W={w}")
    return rgb, depth.astype(np.float64, copy=False), k, gh, gw


class _PatchPooler:
    """Vectorised per-patch reductions over an (H, W) image cut into a (gh, gw) grid.

    Pixel (v, u) belongs to patch ``(v * gh // H) * gw + (u * gw // W)``: exact equal patches
    when the grid divides the image, otherwise bins that differ by at most one pixel. Pixels
    are sorted by patch once, so sums, minima and maxima are single ``reduceat`` calls.
    """

    def __init__(self, h: int, w: int, gh: int, gw: int) -> None:
        rows = (np.arange(h) * gh) // h
        cols = (np.arange(w) * gw) // w
        label = (rows[:, None] * gw + cols[None, :]).ravel()
        self.order = np.argsort(label, kind="stable")
        self.starts = np.searchsorted(label[self.order], np.arange(gh * gw))
        self.pixels = np.bincount(label, minlength=gh * gw).astype(np.float64)  # (P,)

    def _sorted(self, x: np.ndarray) -> np.ndarray:  # (N, H, W, ...) -> (N, H*W, ...)
        n = x.shape[0]
        return x.reshape(n, -1, *x.shape[3:])[:, self.order]

    def sum(self, x: np.ndarray) -> np.ndarray:  # (N, P, ...)
        return np.add.reduceat(self._sorted(x), self.starts, axis=1)

    def min(self, x: np.ndarray) -> np.ndarray:
        return np.minimum.reduceat(self._sorted(x), self.starts, axis=1)

    def max(self, x: np.ndarray) -> np.ndarray:
        return np.maximum.reduceat(self._sorted(x), self.starts, axis=1)


# Channel names of DepthGeometryTeacher, in order (documented in the class docstring).
DEPTH_CHANNELS: tuple[str, ...] = (
    "point_x", "point_y", "point_z",
    "normal_x", "normal_y", "normal_z",
    "normal_spread",
    "depth_mean", "depth_min", "depth_max", "depth_std",
    "valid_fraction",
    "range_mean",
    "plane_offset",
    "view_cosine",
    "edge_fraction",
)  # fmt: skip


@dataclass(frozen=True)
class DepthGeometryConfig:
    max_depth: PosFloat = 100.0  # metres; larger (or non-positive, non-finite) depths are invalid
    edge_threshold: PosFloat = 0.1  # relative depth jump between neighbours that marks an edge


class DepthGeometryTeacher:
    """Viewpoint-dependent 3-D patch features from metric depth and intrinsics (16 channels).

    Camera frame: OpenCV axes (x right, y down, z forward), metres. Pixel centres are at
    integer coordinates (u, v); the point of pixel (u, v) with depth d is
    ``d * ((u - cx) / fx, (v - cy) / fy, 1)``. Per patch, over its valid pixels:

    ====  ===============  ==================================================================
    0-2   point_x/y/z      mean back-projected camera-frame point
    3-5   normal_x/y/z     mean unit surface normal (cross product of the depth-image
                           gradients of the point map), oriented towards the camera
                           (n . p <= 0); over pixels whose 4 neighbours are valid and not
                           across a depth edge
    6     normal_spread    1 - |mean normal|: 0 for a plane, up to 1 for scattered normals
    7-10  depth_mean/min/max/std   statistics of z-depth
    11    valid_fraction   share of the patch's pixels with valid depth (the only non-zero
                           channel's fallback: a patch with no valid pixel is all zeros)
    12    range_mean       mean Euclidean distance of the points from the camera centre
    13    plane_offset     |n . p| of the mean normal and mean point: distance of the patch's
                           tangent plane from the camera
    14    view_cosine      |n . p| / |p|: 1 when the surface faces the camera head-on
    15    edge_fraction    share of valid pixels at a depth discontinuity (relative jump to a
                           neighbour above ``edge_threshold``): occlusion boundaries
    ====  ===============  ==================================================================

    The RGB input is accepted for protocol compatibility and not used.
    """

    name = "depth"

    def __init__(self, config: DepthGeometryConfig | None = None) -> None:
        self.config = config or DepthGeometryConfig()

    @classmethod
    def from_config(cls, cfg: "GeometryTeacherConfig") -> "DepthGeometryTeacher":
        return cls(DepthGeometryConfig(max_depth=cfg.max_depth, edge_threshold=cfg.edge_threshold))

    @property
    def dim(self) -> int:
        return len(DEPTH_CHANNELS)

    @property
    def identity(self) -> str:
        c = self.config
        return f"depth-geometry-v1@max{c.max_depth:g}-edge{c.edge_threshold:g}"

    def patch_features(self, rgb, depth, intrinsics, grid_hw) -> np.ndarray:
        _, z, k, gh, gw = _check_inputs(rgb, depth, intrinsics, grid_hw)
        n, h, w = z.shape
        valid = np.isfinite(z) & (z > 0) & (z <= self.config.max_depth)
        z = np.where(valid, z, 0.0)

        fx, fy = k[:, 0, 0, None, None], k[:, 1, 1, None, None]
        cx, cy = k[:, 0, 2, None, None], k[:, 1, 2, None, None]
        u = np.arange(w, dtype=np.float64)[None, None, :]
        v = np.arange(h, dtype=np.float64)[None, :, None]
        points = np.stack([z * (u - cx) / fx, z * (v - cy) / fy, z], axis=-1)  # (N, H, W, 3)

        # Depth edges: a relative jump to the right or lower neighbour marks both pixels.
        edge = np.zeros_like(valid)
        for axis in (1, 2):
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(None, -1), slice(1, None)
            za, zb = z[tuple(a)], z[tuple(b)]
            both = valid[tuple(a)] & valid[tuple(b)]
            jump = both & (np.abs(za - zb) > self.config.edge_threshold * np.minimum(za, zb))
            edge[tuple(a)] |= jump
            edge[tuple(b)] |= jump

        # Normals from central differences of the point map (one-sided at the border).
        d_du = np.gradient(points, axis=2)
        d_dv = np.gradient(points, axis=1)
        normal = np.cross(d_du, d_dv)
        norm = np.linalg.norm(normal, axis=-1, keepdims=True)
        normal_ok = valid & ~edge & (norm[..., 0] > 0)
        padded = np.pad(valid, ((0, 0), (1, 1), (1, 1)), constant_values=False)
        normal_ok &= padded[:, :-2, 1:-1] & padded[:, 2:, 1:-1] & padded[:, 1:-1, :-2] & padded[:, 1:-1, 2:]
        normal = np.where(normal_ok[..., None], normal / np.maximum(norm, 1e-12), 0.0)
        facing_away = np.sum(normal * points, axis=-1) > 0
        normal = np.where(facing_away[..., None], -normal, normal)

        pool = _PatchPooler(h, w, gh, gw)
        vf = valid.astype(np.float64)
        count = pool.sum(vf)  # (N, P)
        safe = np.maximum(count, 1.0)
        point_mean = pool.sum(points * vf[..., None]) / safe[..., None]  # (N, P, 3)
        depth_mean = pool.sum(z) / safe
        depth_sq = pool.sum(z * z) / safe
        depth_std = np.sqrt(np.maximum(depth_sq - depth_mean**2, 0.0))
        depth_min = pool.min(np.where(valid, z, np.inf))
        depth_max = pool.max(np.where(valid, z, -np.inf))
        range_mean = pool.sum(np.linalg.norm(points, axis=-1) * vf) / safe
        edge_fraction = pool.sum(edge.astype(np.float64)) / safe

        n_count = pool.sum(normal_ok.astype(np.float64))
        normal_mean = pool.sum(normal) / np.maximum(n_count, 1.0)[..., None]
        mean_len = np.linalg.norm(normal_mean, axis=-1)
        has_normal = n_count > 0
        spread = np.where(has_normal, 1.0 - mean_len, 0.0)
        unit_normal = normal_mean / np.maximum(mean_len, 1e-12)[..., None]
        n_dot_p = np.abs(np.sum(unit_normal * point_mean, axis=-1))
        plane_offset = np.where(has_normal, n_dot_p, 0.0)
        p_len = np.linalg.norm(point_mean, axis=-1)
        view_cosine = np.where(has_normal & (p_len > 0), n_dot_p / np.maximum(p_len, 1e-12), 0.0)

        feats = np.concatenate(
            [
                point_mean,
                normal_mean,
                spread[..., None],
                depth_mean[..., None],
                depth_min[..., None],
                depth_max[..., None],
                depth_std[..., None],
                (count / pool.pixels)[..., None],
                range_mean[..., None],
                plane_offset[..., None],
                view_cosine[..., None],
                edge_fraction[..., None],
            ],
            axis=-1,
        )
        feats[count == 0] = 0.0  # no valid depth in the patch: every channel 0
        return feats.astype(np.float32)


# ---------------------------------------------------------------------------------------
# VGGT (facebook/VGGT-1B): docs/formats.md gives the token layout.

VGGT_PATCH = 14
VGGT_WIDTH = 518
VGGT_DIM = 2048


def vggt_input_size(h: int, w: int) -> tuple[int, int]:
    """VGGT's input size for an (h, w) frame: 518 px wide, height scaled by the same factor and
    rounded to a multiple of the 14 px patch (640x480 -> 518x392, a 37x28 patch grid)."""
    height = int(round(h * VGGT_WIDTH / w / VGGT_PATCH)) * VGGT_PATCH
    return max(height, VGGT_PATCH), VGGT_WIDTH


def vggt_tokens_to_grid(tokens, patch_start_idx: int, token_hw: tuple[int, int], grid_hw: tuple[int, int]):
    """Aggregator tokens ``(B, S, P, C)`` -> per-patch features ``(B*S, gh*gw, C)``.

    Drops the camera and register tokens (patch tokens start at ``patch_start_idx``), lays the
    patch tokens out on their (th, tw) grid and resamples it to ``grid_hw`` by area pooling
    (exact averaging of whole cells when the grid divides the token grid)."""
    import torch.nn.functional as F

    b, s, p, c = tokens.shape
    th, tw = token_hw
    if p - patch_start_idx != th * tw:
        raise ValueError(
            f"VGGT tokens have {p - patch_start_idx} patch tokens after index {patch_start_idx}, "
            f"expected {th}x{tw}={th * tw}"
        )
    patches = tokens[:, :, patch_start_idx:].reshape(b * s, th, tw, c).permute(0, 3, 1, 2)
    pooled = F.adaptive_avg_pool2d(patches.float(), grid_hw)  # (B*S, C, gh, gw)
    return pooled.flatten(2).transpose(1, 2)  # (B*S, gh*gw, C)


class VGGTGeometryTeacher:
    """Frozen VGGT aggregator features (2048-D) per patch, from a local checkpoint.

    Each frame is run as its own one-frame sequence, so a frame's features never depend on
    which other frames share its batch (once-per-frame caching stays exact). Depth and
    intrinsics are not used: VGGT infers geometry from RGB alone. ``layer`` picks one of the 24
    aggregator layers (default the last, -1).
    """

    name = "vggt"

    def __init__(
        self,
        checkpoint: str | os.PathLike | None,
        *,
        layer: int = -1,
        device: str = "cpu",
        batch_size: int = 8,
    ) -> None:
        import torch

        if checkpoint is None or not Path(checkpoint).exists():
            raise FileNotFoundError(
                f"geometry teacher 'vggt': checkpoint {checkpoint!r} does not exist; set geometry.checkpoint "
                "to a local VGGT-1B checkpoint (a .pt/.safetensors state dict or a from_pretrained folder)"
            )
        try:
            from vggt.models.vggt import VGGT
        except ImportError as e:
            raise ImportError(
                "geometry teacher 'vggt' needs the 'vggt' package, which is not on PyPI: "
                "pip install git+https://github.com/facebookresearch/vggt (or clone it and pip install -e), "
                "then download the facebook/VGGT-1B weights to a local path and pass it as "
                "geometry.checkpoint; the embedded benchmark uses geometry.name=depth instead"
            ) from e
        path = Path(checkpoint)
        if path.is_dir():
            model = VGGT.from_pretrained(str(path))
        else:
            if path.suffix == ".safetensors":
                from safetensors.torch import load_file

                state = load_file(str(path))
            else:
                state = torch.load(str(path), map_location="cpu", weights_only=True)
            model = VGGT()
            model.load_state_dict(state)
        self.model = model.to(device).eval().requires_grad_(False)
        self.checkpoint = path
        self.layer = layer
        self.device = device
        self.batch_size = batch_size

    @classmethod
    def from_config(cls, cfg: "GeometryTeacherConfig") -> "VGGTGeometryTeacher":
        return cls(cfg.checkpoint, layer=cfg.layer, device=cfg.device, batch_size=cfg.batch_size)

    @property
    def dim(self) -> int:
        return VGGT_DIM

    @property
    def identity(self) -> str:
        return f"vggt@{self.checkpoint.name}-layer{self.layer}"

    def patch_features(self, rgb, depth, intrinsics, grid_hw) -> np.ndarray:
        import torch
        import torch.nn.functional as F

        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"rgb must be (N, H, W, 3) uint8, got {rgb.shape}")
        n, h, w, _ = rgb.shape
        ih, iw = vggt_input_size(h, w)
        out = []
        with torch.no_grad():
            for start in range(0, n, self.batch_size):
                x = torch.from_numpy(np.ascontiguousarray(rgb[start : start + self.batch_size]))
                x = x.permute(0, 3, 1, 2).float().div(255.0).to(self.device)
                x = F.interpolate(x, size=(ih, iw), mode="bilinear", align_corners=False, antialias=True)
                tokens_list, patch_start_idx = self.model.aggregator(x[:, None])  # [B, S=1, 3, H, W]
                grid = vggt_tokens_to_grid(
                    tokens_list[self.layer], patch_start_idx, (ih // VGGT_PATCH, iw // VGGT_PATCH), grid_hw
                )
                out.append(grid.cpu().numpy().astype(np.float32))
        return np.concatenate(out, 0)


@dataclass(frozen=True)
class GeometryTeacherConfig:
    name: Annotated[str, OneOf(GEOMETRY_TEACHERS, "geometry teachers")] = "depth"
    max_depth: PosFloat = 100.0  # depth
    edge_threshold: PosFloat = 0.1  # depth
    checkpoint: str | None = None  # vggt: local checkpoint file or folder
    # vggt: aggregator layer (24 layers; -1 = last)
    layer: Annotated[int, Range(ge=-24, lt=24, hint="one of VGGT's 24 layers")] = -1
    device: str = "cpu"  # vggt
    batch_size: PosInt = 8  # vggt


# Name -> class: the one table of geometry teachers.
GEOMETRY_TEACHERS: dict[str, type] = {"depth": DepthGeometryTeacher, "vggt": VGGTGeometryTeacher}


def build_geometry_teacher(cfg: GeometryTeacherConfig | None = None) -> GeometryTeacher:
    cfg = cfg or GeometryTeacherConfig()
    if cfg.name not in GEOMETRY_TEACHERS:
        raise ConfigError(f"unknown geometry teacher {cfg.name!r}; known: {', '.join(sorted(GEOMETRY_TEACHERS))}")
    return GEOMETRY_TEACHERS[cfg.name].from_config(cfg)
