"""Future-frame selection and the per-step FINE targets of one demonstration.

The rules, as the paper states them (Sec. overview and "Semantic-geometric future
supervision"), with the choices the paper leaves open written down here:

* ``t+ = min(t + k, T)`` with ``k = 10`` (``future_offset``); ``T`` is the index of the last
  frame, so a demonstration of ``T + 1`` frames supervises every step ``t = 0..T``.
* For slot ``j``: if landmark ``j`` is visible in ``o_{t+}`` we use ``t+``; otherwise "its
  nearest subsequent visible observation": the smallest ``t' > t+`` (``t' <= T``) in which it
  is visible. The search therefore starts *at* ``t+`` (inclusive) and never looks back
  before ``t+``. No such frame: slot ``j`` gets no supervision at step ``t``.
* "Visible" means the detector reports the phrase in that frame *and* the box, clipped to
  the image, has a positive area.
* ``B_{t+, j}`` (``box_patches``): a patch of the ``grid_hw`` grid counts when the box
  covers at least ``min_patch_coverage`` of the patch's area; a non-empty box always
  gets at least one patch (the one it overlaps most, lowest index on ties).
* ``mu_j = 1[j <= min(M, S)]``: phrases beyond ``max_slots`` are dropped (first ones kept,
  in mention order) and counted.
* ``j(i)`` (the landmark whose future supervises the implicit token at step ``t``) is the
  first landmark in mention order that is not yet *reached* at step ``t``. Landmark ``j`` is
  reached at its *reach frame* ``r_j`` (reached at ``t`` iff ``t >= r_j``):

  - ``reach_rule="last_visible"`` (default; needs detections only, so it works on real
    data): ``r_j`` is the last frame in which ``j`` is visible. Once the agent is past
    that frame the landmark is behind it for good.
  - ``reach_rule="radius"`` (needs landmark positions, e.g. the simulator's entities):
    ``r_j`` is the first frame in which the agent base is within ``reach_radius_m`` of the
    landmark on the floor plane, else the frame of closest approach.

  When every landmark is reached (the end of the route), ``j(i)`` is the last landmark
  that was ever seen.
  The positive ``y`` uses ``j(i)``'s future frame from the same selection rule; none
  there means no positive for that anchor (counted).

Every skipped (step, slot) pair is counted by reason in ``TargetStats``, per slot index,
so that the figures for any ``S <= max_slots`` can be read off the same store.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import torch

from finevln.core.regions import box_patch_mask, pool_region
from finevln.core.config import NonNegInt, PosFloat, PosInt, Range

SLOT_REASONS = ("supervised", "beyond_M", "never_detected", "not_visible_after_t_plus")
IMPLICIT_REASONS = ("positive", "no_landmark", "not_visible_after_t_plus")


@dataclass(frozen=True)
class TargetConfig:
    """Future-frame selection (Sec. overview, k = 10) and the patch-coverage rule."""

    future_offset: NonNegInt = 10  # k of t+ = min(t + k, T)
    max_slots: PosInt = 18  # the largest S the paper ablates: S = 2/10/18 reuse one store
    grid_hw: tuple[PosInt, PosInt] = (8, 8)  # the f_enc patch grid (Np = 64)
    min_patch_coverage: Annotated[float, Range(gt=0, le=1)] = 0.25  # share of a patch's area the box must cover
    reach_rule: Literal["last_visible", "radius"] = "last_visible"
    reach_radius_m: PosFloat = 1.0  # only for reach_rule="radius"

    @property
    def num_patches(self) -> int:
        return int(self.grid_hw[0] * self.grid_hw[1])


@dataclass
class TargetStats:
    """Counts of every (step, slot) outcome, per slot index, and of every implicit anchor."""

    max_slots: int
    per_slot: list[dict[str, int]] = field(default_factory=list)
    implicit: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    later_frame_used: int = 0  # slot supervised by a frame after t+ (landmark hidden at t+)
    after_last_landmark: int = 0  # steps where every landmark was already reached
    landmarks_dropped_beyond_max_slots: int = 0
    instructions_without_landmark: int = 0

    def __post_init__(self) -> None:
        if not self.per_slot:
            self.per_slot = [dict.fromkeys(SLOT_REASONS, 0) for _ in range(self.max_slots)]
        if not self.implicit:
            self.implicit = dict.fromkeys(IMPLICIT_REASONS, 0)

    def add(self, other: "TargetStats") -> None:
        if other.max_slots != self.max_slots:
            raise ValueError(f"cannot add stats for {other.max_slots} slots to {self.max_slots}")
        for mine, theirs in zip(self.per_slot, other.per_slot):
            for k, v in theirs.items():
                mine[k] = mine.get(k, 0) + v
        for k, v in other.implicit.items():
            self.implicit[k] = self.implicit.get(k, 0) + v
        for name in ("steps", "later_frame_used", "after_last_landmark",
                     "landmarks_dropped_beyond_max_slots", "instructions_without_landmark"):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    def to_dict(self) -> dict:
        return {
            "steps": self.steps,
            "per_slot": [dict(d) for d in self.per_slot],
            "implicit": dict(self.implicit),
            "later_frame_used": self.later_frame_used,
            "after_last_landmark": self.after_last_landmark,
            "landmarks_dropped_beyond_max_slots": self.landmarks_dropped_beyond_max_slots,
            "instructions_without_landmark": self.instructions_without_landmark,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "TargetStats":
        out = cls(max_slots=len(data["per_slot"]))
        out.per_slot = [dict(d) for d in data["per_slot"]]
        out.implicit = dict(data["implicit"])
        for name in ("steps", "later_frame_used", "after_last_landmark",
                     "landmarks_dropped_beyond_max_slots", "instructions_without_landmark"):
            setattr(out, name, int(data[name]))
        return out


@dataclass
class EpisodeTargets:
    """Per-step targets of one demonstration (``S = max_slots``, ``Np`` grid patches)."""

    future_frame: np.ndarray  # (T+1, S) int32 t+_j per step and slot, -1 = no supervision
    future_patch_mask: np.ndarray  # (T+1, S, Np) bool B_{t+, j}
    future_box: np.ndarray  # (T+1, S, 4) float32 normalised xyxy in o_{t+_j}, zeros if none
    current_box: np.ndarray  # (T+1, S, 4) float32 normalised xyxy of landmark j in o_t
    current_box_valid: np.ndarray  # (T+1, S) bool
    landmark_valid: np.ndarray  # (S,) bool mu_j
    implicit_slot: np.ndarray  # (T+1,) int32 j(i), -1 when the instruction has no landmark
    positive_frame: np.ndarray  # (T+1,) int32 t+ of j(i), -1 = no positive
    reach_frame: np.ndarray  # (M',) int32 r_j
    stats: TargetStats

    @property
    def positive_patch_mask(self) -> np.ndarray:  # (T+1, Np) bool B_{t+, j(i)}
        steps = np.arange(len(self.implicit_slot))
        slot = np.clip(self.implicit_slot, 0, None)
        mask = self.future_patch_mask[steps, slot]
        return mask & (self.positive_frame >= 0)[:, None]


def future_step(t: int, last_frame: int, k: int) -> int:
    """``t+ = min(t + k, T)``."""
    return min(t + k, last_frame)


def select_future_frames(visible: np.ndarray, k: int) -> np.ndarray:
    """For every step t and landmark j: t+ if visible there, else the nearest later visible
    frame, else -1. ``visible`` is ``(T+1, M)`` bool; the result is ``(T+1, M)`` int32."""
    visible = np.asarray(visible, dtype=bool)
    n, m = visible.shape
    # next_visible[s, j] = smallest s' >= s with visible[s', j], else -1 (one backward sweep).
    next_visible = np.full((n + 1, m), -1, dtype=np.int64)
    for s in range(n - 1, -1, -1):
        next_visible[s] = np.where(visible[s], s, next_visible[s + 1])
    t_plus = np.minimum(np.arange(n) + k, n - 1)
    return next_visible[t_plus].astype(np.int32)


def clip_boxes(boxes: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    h, w = image_hw
    out = np.asarray(boxes, dtype=np.float64).copy()
    out[..., 0::2] = np.clip(out[..., 0::2], 0.0, w)
    out[..., 1::2] = np.clip(out[..., 1::2], 0.0, h)
    return out


def box_area(boxes: np.ndarray) -> np.ndarray:
    return np.clip(boxes[..., 2] - boxes[..., 0], 0, None) * np.clip(boxes[..., 3] - boxes[..., 1], 0, None)


def box_patches(
    boxes: np.ndarray, image_hw: tuple[int, int], grid_hw: tuple[int, int], min_coverage: float
) -> np.ndarray:
    """``B`` of pixel xyxy boxes: ``boxes (..., 4)`` -> ``(..., Np)`` bool, through the one rule
    ``finevln.core.regions.box_patch_mask`` (area coverage >= ``min_coverage``, at least the
    most-overlapped patch of a non-empty box)."""
    h, w = image_hw
    b = torch.from_numpy(clip_boxes(boxes, image_hw) / np.array([w, h, w, h], np.float64))
    return box_patch_mask(b, None, grid_hw, min_coverage).numpy()


def normalise_boxes(boxes: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    h, w = image_hw
    b = clip_boxes(boxes, image_hw)
    return (b / np.array([w, h, w, h], dtype=np.float64)).astype(np.float32)


def reach_frames(
    visible: np.ndarray,
    rule: str = "last_visible",
    agent_positions: np.ndarray | None = None,
    landmark_positions: np.ndarray | None = None,
    radius_m: float = 1.0,
) -> np.ndarray:
    """``r_j`` per landmark (see the module docstring); ``-1`` for a landmark never visible
    under ``last_visible`` (it is then reached from the start and never supervises)."""
    visible = np.asarray(visible, dtype=bool)
    n, m = visible.shape
    if rule == "last_visible":
        last = np.full(m, -1, dtype=np.int32)
        for j in range(m):
            idx = np.nonzero(visible[:, j])[0]
            if len(idx):
                last[j] = idx[-1]
        return last
    if rule == "radius":
        if agent_positions is None or landmark_positions is None:
            raise ValueError("reach_rule='radius' needs agent positions and landmark positions")
        lm = np.asarray(landmark_positions, dtype=np.float64).reshape(m, 3)
        pos = np.asarray(agent_positions, dtype=np.float64).reshape(n, 3)
        d = np.hypot(pos[:, None, 0] - lm[None, :, 0], pos[:, None, 2] - lm[None, :, 2])  # (T+1, M)
        within = d <= radius_m
        first = np.where(within.any(axis=0), np.argmax(within, axis=0), np.argmin(d, axis=0))
        return first.astype(np.int32)
    raise ValueError(f"unknown reach rule {rule!r}; known: last_visible, radius")


def implicit_slots(reach: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """``j(i)`` per step: the first landmark with ``r_j > t``, else (all reached) the last
    landmark that was ever seen (``r_j >= 0``; the last one if none was).
    Returns ``(slot (T+1,) int32, after_last (T+1,) bool)``; slot -1 when there are none."""
    reach = np.asarray(reach)
    m = len(reach)
    if m == 0:
        return np.full(num_frames, -1, np.int32), np.zeros(num_frames, bool)
    t = np.arange(num_frames)[:, None]
    not_reached = reach[None, :] > t  # (T+1, M)
    any_left = not_reached.any(axis=1)
    seen = np.nonzero(reach >= 0)[0]
    last = int(seen[-1]) if len(seen) else m - 1
    slot = np.where(any_left, np.argmax(not_reached, axis=1), last).astype(np.int32)
    return slot, ~any_left


def episode_targets(
    landmark_boxes: np.ndarray,
    landmark_visible: np.ndarray,
    image_hw: tuple[int, int],
    config: TargetConfig,
    *,
    num_phrases: int | None = None,
    agent_positions: np.ndarray | None = None,
    landmark_positions: np.ndarray | None = None,
) -> EpisodeTargets:
    """All per-step targets of one demonstration from the detector's output for its parsed
    landmarks. ``landmark_boxes (T+1, M, 4)`` pixel xyxy, ``landmark_visible (T+1, M)``;
    ``num_phrases`` is the parser's M before truncation (for the dropped-landmark count)."""
    boxes = np.asarray(landmark_boxes, dtype=np.float64)
    visible = np.asarray(landmark_visible, dtype=bool)
    if boxes.ndim != 3 or boxes.shape[-1] != 4 or visible.shape != boxes.shape[:2]:
        raise ValueError(
            f"landmark boxes must be (T+1, M, 4) and visibility (T+1, M); got {boxes.shape} and {visible.shape}"
        )
    n, m_all = visible.shape
    S, Np = config.max_slots, config.num_patches
    m = min(m_all, S)
    boxes, visible = boxes[:, :m], visible[:, :m]
    if landmark_positions is not None:
        landmark_positions = np.asarray(landmark_positions)[:m]
    stats = TargetStats(max_slots=S, steps=n)
    total_phrases = m_all if num_phrases is None else num_phrases
    stats.landmarks_dropped_beyond_max_slots = max(0, total_phrases - S)
    stats.instructions_without_landmark = int(total_phrases == 0)

    patches = box_patches(boxes, image_hw, config.grid_hw, config.min_patch_coverage)  # (T+1, M, Np)
    visible = visible & patches.any(axis=-1)  # a degenerate box is not a usable detection
    chosen = select_future_frames(visible, config.future_offset)  # (T+1, M)

    future_frame = np.full((n, S), -1, np.int32)
    future_frame[:, :m] = chosen
    future_patch_mask = np.zeros((n, S, Np), bool)
    future_box = np.zeros((n, S, 4), np.float32)
    norm = normalise_boxes(boxes, image_hw)  # (T+1, M, 4)
    steps = np.arange(n)
    for j in range(m):
        ok = chosen[:, j] >= 0
        src = chosen[ok, j]
        future_patch_mask[ok, j] = patches[src, j]
        future_box[ok, j] = norm[src, j]
    current_box = np.zeros((n, S, 4), np.float32)
    current_box_valid = np.zeros((n, S), bool)
    current_box[:, :m] = np.where(visible[..., None], norm, 0.0)
    current_box_valid[:, :m] = visible

    t_plus = np.minimum(steps + config.future_offset, n - 1)
    ever = visible.any(axis=0)  # (M,)
    for j in range(S):
        d = stats.per_slot[j]
        if j >= m:
            d["beyond_M"] += n
            continue
        ok = chosen[:, j] >= 0
        d["supervised"] += int(ok.sum())
        if not ever[j]:
            d["never_detected"] += n
        else:
            d["not_visible_after_t_plus"] += int((~ok).sum())
        stats.later_frame_used += int((chosen[ok, j] > t_plus[ok]).sum())

    reach = reach_frames(visible, config.reach_rule, agent_positions, landmark_positions,
                         config.reach_radius_m)
    slot, after_last = implicit_slots(reach, n)
    positive_frame = np.where(slot >= 0, future_frame[steps, np.clip(slot, 0, None)], -1).astype(np.int32)
    stats.implicit["no_landmark"] += int((slot < 0).sum())
    stats.implicit["positive"] += int((positive_frame >= 0).sum())
    stats.implicit["not_visible_after_t_plus"] += int(((slot >= 0) & (positive_frame < 0)).sum())
    stats.after_last_landmark += int(after_last.sum())

    landmark_valid = np.zeros(S, bool)
    landmark_valid[:m] = True
    return EpisodeTargets(
        future_frame=future_frame,
        future_patch_mask=future_patch_mask,
        future_box=future_box,
        current_box=current_box,
        current_box_valid=current_box_valid,
        landmark_valid=landmark_valid,
        implicit_slot=slot,
        positive_frame=positive_frame,
        reach_frame=reach.astype(np.int32),
        stats=stats,
    )


def pool_patches(features: np.ndarray, patch_mask: np.ndarray) -> np.ndarray:
    """``Pool(f | B)`` (Eq. implicit_positive) on numpy arrays, through the one
    ``finevln.core.regions.pool_region``: ``features (..., Np, D)``, ``patch_mask (..., Np)`` ->
    ``(..., D)`` float32; zeros where the mask is empty."""
    f = torch.from_numpy(np.asarray(features, dtype=np.float32))
    return pool_region(f, torch.from_numpy(np.asarray(patch_mask, dtype=bool))).numpy().astype(np.float32)
