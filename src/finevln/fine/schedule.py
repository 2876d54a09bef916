"""The two-phase schedule of Eq. (total): L_total = w_a L_action + w_e L_exp + w_i L_imp.

Phase 1 (first half of training, Sec. Implementation Details): (w_a, w_e, w_i) =
(0.3, 1.0, 1.0), cross-episode negatives only. Phase 2 (second half): (1.0, 0.3, 0.3), and
the world-model counterfactual negatives join the negative set.

Baselines are "the same run with w_e = w_i = 0" and the same step budget: the action weight
keeps its schedule (with Adam a constant loss scale is nearly a no-op, and keeping it makes
the baseline the exact same run minus the auxiliary terms).
"""

from __future__ import annotations

from dataclasses import dataclass

from finevln.fine.config import FineConfig

PHASE1_WEIGHTS = (0.3, 1.0, 1.0)  # (w_a, w_e, w_i)
PHASE2_WEIGHTS = (1.0, 0.3, 0.3)


@dataclass(frozen=True)
class LossWeights:
    w_a: float
    w_e: float
    w_i: float
    phase: int  # kappa in {1, 2}; counterfactual negatives only in phase 2

    def total(self, action, explicit, implicit):
        """Eq. (total), written once so every trainer sums the terms the same way."""
        return self.w_a * action + self.w_e * explicit + self.w_i * implicit


def phase_at(step: int, total_steps: int, cfg: FineConfig) -> int:
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return 1 if step < cfg.phase_split * total_steps else 2


def loss_weights(step: int, total_steps: int, cfg: FineConfig) -> LossWeights:
    """Weights at optimisation step ``step`` (0-based) of ``total_steps``."""
    phase = phase_at(step, total_steps, cfg)
    w_a, w_e, w_i = PHASE1_WEIGHTS if phase == 1 else PHASE2_WEIGHTS
    if not cfg.trains_aux:  # baseline / capacity-matched control
        w_e = w_i = 0.0
    if not cfg.explicit:  # implicit only
        w_e = 0.0
    if not cfg.implicit:  # explicit only
        w_i = 0.0
    return LossWeights(w_a=w_a, w_e=w_e, w_i=w_i, phase=phase)


def uses_counterfactuals(phase: int, cfg: FineConfig) -> bool:
    """Eq. (negative_sets): H_cf joins only in phase 2 and only with world-model negatives on."""
    if phase not in (1, 2):
        raise ValueError(f"phase must be 1 or 2, got {phase}")
    return phase == 2 and cfg.world_model_negatives
