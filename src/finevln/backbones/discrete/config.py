"""Config of the discrete-action head (NaVILA class)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from finevln.core.config import NonNegFloat, PosInt


@dataclass(frozen=True)
class DiscreteHeadConfig:
    """NaVILA-class head over STOP / FORWARD / LEFT / RIGHT."""

    chunk_size: PosInt = 1  # predict the next C actions (a_t first); act executes a_t
    # STOP-imbalance remedy (NaVILA rebalances stop and turn samples): class weights in the
    # cross-entropy, "fixed" from ``class_weights`` or computed from the training set's action
    # frequencies; weights are normalised so their frequency-weighted mean is 1.
    rebalance: Literal["none", "fixed", "inverse_frequency", "inverse_sqrt_frequency"] = "inverse_sqrt_frequency"
    class_weights: tuple[NonNegFloat, NonNegFloat, NonNegFloat, NonNegFloat] = (1.0, 1.0, 1.0, 1.0)  # STOP, FORWARD, LEFT, RIGHT
