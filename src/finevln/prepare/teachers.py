"""Frozen teachers and the ``TargetProvider``: where the FINE targets of a batch come from.

``SemanticTeacher`` is f_enc, the backbone's frozen visual patch encoder (Eq. future_targets:
s_{j,p} = f_enc(o_{t+})_p). For the embedded default it is the frozen vision tower of
``finevln.encoders.vision``, which is also the policy's visual encoder, so the same per-frame
features serve as policy input (history, current) and as semantic targets. The geometric
teacher f_geo is ``finevln.prepare.geometry.GeometryTeacher``.

Two providers of ``FineTargets``:

* ``CachedTargetProvider``: the prepared store's targets, assembled by the loader (teachers
  ran once per frame in ``finevln prepare``). The default.
* ``OnlineTargetProvider``: for data too large to cache (R2R-CE at 518 px): the loader hands
  over the batch's *future frames only* (``FutureFrames``: each distinct frame once, plus
  per-slot indices and patch masks from the store), and the frozen teachers run inside the
  training step under ``torch.no_grad()``, each distinct frame once. Counterfactual negatives
  are small pooled vectors and always come from the store.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from finevln.core.regions import pool_region
from finevln.core.batch import FineTargets, NavBatch


@runtime_checkable
class SemanticTeacher(Protocol):
    """f_enc: ``encode(rgb (N, H, W, 3) uint8) -> (N, Np, dim)`` float32 numpy, row-major
    patches of ``grid_hw``."""

    @property
    def dim(self) -> int: ...

    @property
    def grid_hw(self) -> tuple[int, int]: ...

    @property
    def identity(self) -> str: ...

    def encode(self, rgb: np.ndarray) -> np.ndarray: ...


class VisionTowerTeacher:
    """Adapts a frozen vision tower (``tower.encode(rgb uint8 (N, H, W, 3)) -> (N, Np, D)``
    tensor, e.g. ``finevln.encoders.vision``'s) to ``SemanticTeacher``: eval mode, no gradients,
    float32 numpy out, batched."""

    def __init__(self, tower: Any, *, identity: str | None = None, grid_hw: tuple[int, int] | None = None,
                 dim: int | None = None, batch_size: int = 64) -> None:
        if not callable(getattr(tower, "encode", None)):
            raise TypeError(f"{type(tower).__name__} has no encode(rgb) method; a vision tower needs one")
        self.tower = tower
        self.batch_size = int(batch_size)
        self._identity = identity or str(getattr(tower, "identity", type(tower).__name__))
        self._grid_hw = tuple(grid_hw or getattr(tower, "grid_hw", (8, 8)))
        self._dim = dim if dim is not None else getattr(tower, "dim", getattr(tower, "feature_dim", None))
        if hasattr(tower, "eval"):
            tower.eval()

    @property
    def dim(self) -> int:
        if self._dim is None:
            raise ValueError("the vision tower does not say its feature width; pass dim=")
        return int(self._dim)

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self._grid_hw  # type: ignore[return-value]

    @property
    def identity(self) -> str:
        return self._identity

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be (N, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        out = []
        with torch.no_grad():
            for i in range(0, len(rgb), self.batch_size):
                f = self.tower.encode(rgb[i : i + self.batch_size])
                f = f.detach().float().cpu().numpy() if isinstance(f, torch.Tensor) else np.asarray(f, np.float32)
                out.append(f)
        feats = np.concatenate(out, 0) if out else np.zeros((0, self.grid_hw[0] * self.grid_hw[1], self.dim), np.float32)
        if self._dim is None and len(feats):
            self._dim = feats.shape[-1]
        return feats.astype(np.float32, copy=False)


@dataclass
class FutureFrames:
    """The future frames one batch needs, each distinct frame once (F of them), with the
    store's selection (which frame and which patches supervise each slot)."""

    rgb: np.ndarray  # (F, H, W, 3) uint8
    depth: np.ndarray  # (F, H, W) float32 metres
    intrinsics: np.ndarray  # (F, 3, 3)
    slot_frame: torch.Tensor  # (B, S) int64 index into the F frames, -1 = no supervision
    future_patch_mask: torch.Tensor  # (B, S, Np) bool B_{t+, j}
    future_box: torch.Tensor  # (B, S, 4)
    positive_frame: torch.Tensor  # (B,) int64 index into the F frames, -1 = no positive
    positive_patch_mask: torch.Tensor  # (B, Np) bool B_{t+, j(i)}
    episode_index: torch.Tensor  # (B,)
    counterfactual: torch.Tensor  # (B, K, Ds) pooled, from the store
    counterfactual_valid: torch.Tensor  # (B, K) bool


@runtime_checkable
class TargetProvider(Protocol):
    """Gives the batch's ``FineTargets`` inside the training step."""

    def targets(self, batch: NavBatch, future: FutureFrames | None = None) -> FineTargets: ...


class CachedTargetProvider:
    """Targets the loader assembled from the prepared store (teachers already ran)."""

    def targets(self, batch: NavBatch, future: FutureFrames | None = None) -> FineTargets:
        if batch.fine is None:
            raise ValueError("the batch carries no FINE targets: build the dataset with with_fine=True")
        return batch.fine


class OnlineTargetProvider:
    """Runs the frozen teachers on the batch's future frames (each distinct frame once)."""

    def __init__(self, semantic: SemanticTeacher, geometry: Any, grid_hw: tuple[int, int] | None = None) -> None:
        self.semantic = semantic
        self.geometry = geometry
        self.grid_hw = tuple(grid_hw or semantic.grid_hw)

    def targets(self, batch: NavBatch | None, future: FutureFrames | None = None) -> FineTargets:
        if future is None:
            raise ValueError("OnlineTargetProvider needs the batch's FutureFrames (PreparedDataset(targets='frames'))")
        with torch.no_grad():
            return self._compute(future)

    def _compute(self, fut: FutureFrames) -> FineTargets:
        n_frames = len(fut.rgb)
        if n_frames:
            sem = torch.from_numpy(np.ascontiguousarray(self.semantic.encode(fut.rgb), dtype=np.float32))
            geo = torch.from_numpy(np.ascontiguousarray(
                self.geometry.patch_features(fut.rgb, fut.depth, fut.intrinsics, self.grid_hw), dtype=np.float32))
        else:
            np_ = int(fut.future_patch_mask.shape[-1])
            sem = torch.zeros(0, np_, self.semantic.dim)
            geo = torch.zeros(0, np_, int(self.geometry.dim))
        slot_ok = fut.slot_frame >= 0  # (B, S)
        idx = fut.slot_frame.clamp_min(0)
        B, S = idx.shape
        pad = lambda table: torch.cat([table, torch.zeros(1, *table.shape[1:])])  # index n_frames = zeros
        safe = torch.where(slot_ok, idx, torch.full_like(idx, n_frames))
        future_semantic = pad(sem)[safe] * slot_ok[..., None, None]  # (B, S, Np, Ds)
        future_geometric = pad(geo)[safe] * slot_ok[..., None, None]
        pos_ok = fut.positive_frame >= 0
        pos_safe = torch.where(pos_ok, fut.positive_frame, torch.full_like(fut.positive_frame, n_frames))
        positive = pool_region(pad(sem)[pos_safe], fut.positive_patch_mask & pos_ok[:, None])
        return FineTargets(
            future_patch_mask=fut.future_patch_mask & slot_ok[..., None],
            future_semantic=future_semantic,
            future_geometric=future_geometric,
            future_box=fut.future_box * slot_ok[..., None],
            positive=positive,
            positive_valid=pos_ok,
            episode_index=fut.episode_index,
            counterfactual=fut.counterfactual,
            counterfactual_valid=fut.counterfactual_valid,
        )


def encode_frames(teacher: SemanticTeacher, rgb: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """f_enc of every frame, once, batched: ``(N, H, W, 3)`` -> ``(N, Np, D)`` float32."""
    parts = [np.asarray(teacher.encode(rgb[i : i + batch_size]), np.float32) for i in range(0, len(rgb), batch_size)]
    if not parts:
        gh, gw = teacher.grid_hw
        return np.zeros((0, gh * gw, teacher.dim), np.float32)
    return np.concatenate(parts, 0)
