"""The typed training batch. One sample is one step t of one demonstration.

The frozen vision tower f_enc runs once per frame during preparation, so training reads its
patch features instead of pixels (``frames`` is only filled for online use). Shapes:
B batch, Li instruction tokens, Th history frames, Np patches (f_enc grid), Df f_enc width,
S landmark slots, Dt text-embedding width, Ds semantic-teacher width (= Df here),
Dg geometry-teacher width, C action-chunk length, K counterfactual negatives per anchor.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


@dataclass
class FineTargets:
    """Future supervision for FINE, assembled by the loader from the prepared store."""

    future_patch_mask: torch.Tensor  # (B, S, Np) bool   B_{t+, j}; all False = no supervision
    future_semantic: torch.Tensor  # (B, S, Np, Ds) s_{j,p} = f_enc(o_{t+_j})_p, or a frame pool (below)
    future_geometric: torch.Tensor  # (B, S, Np, Dg) g_{j,p} = f_geo(o_{t+_j})_p, or a frame pool
    future_box: torch.Tensor  # (B, S, 4) normalised xyxy of landmark j's box in o_{t+_j}
    positive: torch.Tensor  # (B, Ds) y_{t+} = Pool(f_enc(o_{t+}) | B_{t+, j(i)})
    positive_valid: torch.Tensor  # (B,) bool, the anchor has a positive (j(i) visible later)
    episode_index: torch.Tensor  # (B,) int64, m(i): negatives never come from the same episode
    counterfactual: torch.Tensor  # (B, K, Ds) pooled f_enc over re-detected boxes after divergence
    counterfactual_valid: torch.Tensor  # (B, K) bool, a variable number per anchor (maybe none)
    # Frame pool (the store's loader): future_semantic / future_geometric are (U, Np, D), the
    # batch's U distinct future frames, and future_frame (B, S) int64 names slot j's frame
    # o_{t+_j} in the pool (-1 = none). With 1-2 landmarks per instruction most of the S slots
    # are empty, so the loader never builds the dense (B, S, Np, D) targets. None = dense.
    future_frame: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> "FineTargets":
        return FineTargets(**{f.name: None if getattr(self, f.name) is None else getattr(self, f.name).to(device)
                              for f in fields(self)})

    def slot_targets(self, name: str) -> torch.Tensor:
        """``future_semantic`` or ``future_geometric`` as dense (B, S, Np, D) (zeros where a slot
        has no frame), whichever way the batch holds them; for tests and diagnostics."""
        value = getattr(self, f"future_{name}")
        if self.future_frame is None:
            return value
        frame = self.future_frame
        dense = value.new_zeros((*frame.shape, *value.shape[1:]))
        dense[frame >= 0] = value[frame[frame >= 0]]
        return dense


@dataclass
class NavBatch:
    """Inputs and action targets for one optimisation step."""

    instruction_ids: torch.Tensor  # (B, Li) int64 (MiniLM tokenizer ids)
    instruction_mask: torch.Tensor  # (B, Li) bool, True = real token
    history_features: torch.Tensor  # (B, Th, Np, Df) f_enc of past frames (zeros where padded)
    history_mask: torch.Tensor  # (B, Th) bool, True = real frame
    current_features: torch.Tensor  # (B, Np, Df) X_t = f_enc(o_t)
    landmark_text: torch.Tensor  # (B, S, Dt) frozen text embedding c_j of parsed phrase j
    landmark_valid: torch.Tensor  # (B, S) bool  mu_j = 1[j <= min(M, S)]
    current_boxes: torch.Tensor  # (B, S, 4) normalised xyxy of landmark j detected in o_t
    current_boxes_valid: torch.Tensor  # (B, S) bool
    action: torch.Tensor  # (B,) int64 expert action a_t (Action ids)
    action_chunk: torch.Tensor  # (B, C) int64 next C expert actions, -100 past the end
    trajectory: torch.Tensor  # (B, C, 3) future (dx, dy, dyaw) in the current agent frame
    trajectory_mask: torch.Tensor  # (B, C) bool, True = real waypoint
    stop: torch.Tensor  # (B,) float, 1 where the expert stops at t
    episode_index: torch.Tensor  # (B,) int64
    step_index: torch.Tensor  # (B,) int64 t
    fine: FineTargets | None = None  # None for a plain baseline run

    @property
    def batch_size(self) -> int:
        return int(self.action.shape[0])

    def to(self, device: torch.device | str) -> "NavBatch":
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to(device) if v is not None else None
        return NavBatch(**out)


@dataclass(frozen=True)
class DataDims:
    """Widths and counts the policy is built for; every data source reports them."""

    feature_dim: int  # Df, f_enc width
    grid_hw: tuple[int, int]  # f_enc patch grid (Np = gh * gw)
    text_dim: int  # Dt, landmark-phrase embedding width
    semantic_dim: int  # Ds (= Df: f_enc is the semantic teacher)
    geometric_dim: int  # Dg
    num_slots: int  # S
    history_frames: int  # Th
    chunk: int  # C, action/waypoint chunk length
    has_fine_targets: bool  # the source provides FineTargets

    @property
    def num_patches(self) -> int:
        return self.grid_hw[0] * self.grid_hw[1]
