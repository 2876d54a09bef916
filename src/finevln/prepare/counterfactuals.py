"""Same-scene counterfactual negatives (Sec. "Same-scene counterfactuals", Implementation
details): a world model W is rolled out for H = 10 steps from o_t with the demonstrated next
actions, the last 2 of them heading-flipped; only frames after the divergence are kept, the
landmark j(i) is re-detected in them, and f_enc is pooled over its box.

Indexing. Frame ``u`` is the observation before action ``u``. The demonstrated actions after
``t`` are ``a_t .. a_{t+n-1}`` with ``n = min(H, T - t)`` (the final STOP is never rolled
out, so near the end of an episode the rollout is shorter). The last ``f = min(2, n)`` of
them are flipped. As the paper has it, t_div = t + H - k + 1 (t + n - f + 1 here) and only
frames ``t~ > max(t, t_div)`` are kept (``finevln.core.regions.post_divergence_frames``, the
one rule): frame t+10 at H = 10, k = 2, so ``K = 1``. (An earlier version also kept t+9, the
first frame produced by a flipped action; its landmark features were near-duplicates of the
positive, cosine 0.88-0.92 in standardised f_enc space.) A rollout whose frames are not
finite (``NonFiniteRollout`` from a diverged learned model) is skipped and counted
(``non_finite_rollout``); nothing of it is written. A kept frame that
is bit-identical to the demonstrated frame of the same index (a flipped action that changed
nothing, e.g. a blocked move) is dropped as a near-duplicate and counted.

Heading flip (``heading_flip``): TURN_LEFT <-> TURN_RIGHT. MOVE_FORWARD has no heading to
flip in VLN-CE's discrete action set (there is no backward step); it becomes a turn,
``forward_flip`` = "left" (default) or "right", so the counterfactual leaves the route.

``WorldModel`` fits both the simulator (restores a snapshot: the state at ``t`` is the
episode start plus the demonstrated actions, ``RolloutContext.past_actions``) and a learned
action-conditioned video model, which reads ``RolloutContext.context_frames`` (the last
observations up to o_t) and generates frames for the actions. A learned model must be
trained on the *training split only* (the paper fine-tunes NanoWM on R2R-CE train), so that
negatives never leak validation scenes; its ``identity`` goes into the store's manifest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, ClassVar, Literal

import numpy as np

from finevln.core.config import PosInt, Rule
from finevln.core.regions import post_divergence_frames
from finevln.core.episodes import Episode
from finevln.core.actions import Action
from finevln.worldmodels.base import NonFiniteRollout, Rollout, RolloutContext, WorldModel

CF_REASONS = (
    "rollouts",
    "negatives",
    "anchor_without_positive",
    "no_future_actions",
    "identical_to_demonstration",
    "not_detected",
    "non_finite_rollout",
)


@dataclass(frozen=True)
class CounterfactualConfig:
    horizon: PosInt = 10  # H
    num_flipped: PosInt = 2  # the last 2 actions are heading-flipped
    forward_flip: Literal["left", "right"] = "left"
    # K: frames kept per anchor (the latest ones when more); with k flipped actions at most
    # k - 1 frames lie after t_div (post_divergence_frames), so 1 at the paper's k = 2
    max_negatives: PosInt = 1
    drop_identical: bool = True  # drop rollout frames equal to the demonstrated frame

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("num_flipped", lambda c: c.num_flipped <= c.horizon, "must be in [1, horizon={horizon}], got {num_flipped}"),
    )


def heading_flip(action: int, forward_flip: str = "left") -> int:
    """LEFT <-> RIGHT; FORWARD -> the ``forward_flip`` turn; STOP stays STOP."""
    a = Action(int(action))
    if a == Action.TURN_LEFT:
        return int(Action.TURN_RIGHT)
    if a == Action.TURN_RIGHT:
        return int(Action.TURN_LEFT)
    if a == Action.MOVE_FORWARD:
        return int(Action.TURN_LEFT if forward_flip == "left" else Action.TURN_RIGHT)
    return int(a)


def counterfactual_actions(
    actions: np.ndarray, t: int, config: CounterfactualConfig
) -> tuple[np.ndarray, int]:
    """The perturbed action sequence from step ``t`` and ``keep_from``: the rollout frames
    produced by ``actions[keep_from:]`` are the ones after divergence. ``n = 0`` near the end."""
    last = len(actions) - 1  # T: a_T is STOP
    n = max(0, min(config.horizon, last - t))
    seq = np.asarray(actions[t : t + n], dtype=np.int64).copy()
    f = min(config.num_flipped, n)
    for i in range(n - f, n):
        seq[i] = heading_flip(int(seq[i]), config.forward_flip)
    kept = post_divergence_frames(t, n, f)  # action i produces frame t + i + 1
    return seq, (kept.start - t - 1) if len(kept) else n


# Re-detection of landmark j(i) in rollout frames: (rollout, phrase, entity_id) ->
# (boxes (n, 4) pixel xyxy, visible (n,) bool).
Redetector = Callable[[Rollout, str, "int | None"], "tuple[np.ndarray, np.ndarray]"]


def simulator_redetect(rollout: Rollout, phrase: str, entity_id: int | None) -> tuple[np.ndarray, np.ndarray]:
    """The simulator's instance boxes of the landmark's entity in the rollout frames."""
    n = len(rollout.rgb)
    if rollout.boxes is None or rollout.entity_ids is None or entity_id is None:
        raise ValueError(
            f"landmark {phrase!r}: simulator re-detection needs instance boxes in the rollout and the "
            "landmark's entity id; use a learned-model re-detector (a Detector on the frames) instead"
        )
    hit = np.nonzero(np.asarray(rollout.entity_ids) == int(entity_id))[0]
    if len(hit) == 0:
        return np.zeros((n, 4), np.float32), np.zeros(n, bool)
    return rollout.boxes[:, hit[0]], rollout.visible[:, hit[0]]


@dataclass
class EpisodeCounterfactuals:
    frames: np.ndarray  # (F, H, W, 3) uint8 kept rollout frames of the whole episode
    patch_mask: np.ndarray  # (F, Np) bool the re-detected box of j(i) on the patch grid
    slot_index: np.ndarray  # (T+1, K) int32 index into frames, -1 = no negative
    frame_step: np.ndarray  # (T+1, K) int32 t~ of each negative, -1 = none
    counts: dict[str, int]


def episode_counterfactual_frames(
    demo_actions: np.ndarray,
    demo_rgb: np.ndarray,
    episode: Episode,
    implicit_slot: np.ndarray,
    positive_frame: np.ndarray,
    phrases: list[str],
    entity_ids: list[int | None],
    world_model: WorldModel,
    redetect: Redetector,
    patches_of: Callable[[np.ndarray], np.ndarray],
    config: CounterfactualConfig,
    context_len: int = 1,
    poses: tuple[np.ndarray, np.ndarray] | None = None,
    plans: np.ndarray | None = None,
) -> EpisodeCounterfactuals:
    """Roll out every anchor of one demonstration that has a positive; keep the re-detected
    post-divergence frames (pooling f_enc over them is the caller's, batched once).

    A DAgger rollout: ``demo_actions`` are the actions it executed (the realised future the
    positives come from) and ``poses`` (positions (T+1, 3), yaws (T+1,)) put the world model at
    each o_t; ``plans`` (T+1, L), where the executed moves were continuous (no discrete action
    to flip), are the expert's next actions from each frame, which the rollout follows instead."""
    n_frames, K = len(demo_actions), config.max_negatives
    counts = dict.fromkeys(CF_REASONS, 0)
    slot_index = np.full((n_frames, K), -1, np.int32)
    frame_step = np.full((n_frames, K), -1, np.int32)
    frames, masks = [], []
    for t in range(n_frames):
        j = int(implicit_slot[t])
        if j < 0 or positive_frame[t] < 0:
            counts["anchor_without_positive"] += 1
            continue
        if plans is None:
            actions, keep_from = counterfactual_actions(demo_actions, t, config)
        else:  # the plan as a sequence that ends in STOP, as a demonstration does
            plan = plans[t][plans[t] >= 0]
            plan = plan if len(plan) and plan[-1] == Action.STOP else np.append(plan, int(Action.STOP))
            actions, keep_from = counterfactual_actions(plan, 0, config)
        if len(actions) <= keep_from:  # no frame after t_div (the episode ends too soon)
            counts["no_future_actions"] += 1
            continue
        context = RolloutContext(
            episode=episode,
            step=t,
            past_actions=np.asarray(demo_actions[:t], np.int64),
            context_frames=demo_rgb[max(0, t - context_len + 1) : t + 1] if demo_rgb is not None else None,
            pose=None if poses is None else (poses[0][t], float(poses[1][t])),
        )
        try:
            roll = world_model.rollout(context, actions, keep_from)
        except NonFiniteRollout:  # a learned model that diverged: skipped and counted, never written
            counts["non_finite_rollout"] += 1
            continue
        rgb = np.asarray(roll.rgb)
        if rgb.dtype != np.uint8 and not np.isfinite(rgb).all():
            counts["non_finite_rollout"] += 1
            continue
        counts["rollouts"] += 1
        boxes, visible = redetect(roll, phrases[j], entity_ids[j])
        patch = patches_of(np.asarray(boxes))  # (n, Np)
        keep = []
        for i, step in enumerate(roll.steps):
            if config.drop_identical and demo_rgb is not None and step < n_frames and np.array_equal(
                roll.rgb[i], demo_rgb[step]
            ):
                counts["identical_to_demonstration"] += 1
                continue
            if not (visible[i] and patch[i].any()):
                counts["not_detected"] += 1
                continue
            keep.append(i)
        for k, i in enumerate(keep[-K:]):
            slot_index[t, k] = len(frames)
            frame_step[t, k] = int(roll.steps[i])
            frames.append(roll.rgb[i])
            masks.append(patch[i])
        counts["negatives"] += len(keep[-K:])
    h, w = (demo_rgb.shape[1:3] if demo_rgb is not None and len(demo_rgb) else (1, 1))
    return EpisodeCounterfactuals(
        frames=np.stack(frames) if frames else np.zeros((0, h, w, 3), np.uint8),
        patch_mask=np.stack(masks) if masks else patches_of(np.zeros((0, 4), np.float32)),
        slot_index=slot_index,
        frame_step=frame_step,
        counts=counts,
    )
