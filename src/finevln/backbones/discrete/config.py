"""Config of the discrete-action head (NaVILA class)."""

from __future__ import annotations

from dataclasses import dataclass

from finevln.core.config import ConfigError

REBALANCE = ("none", "fixed", "inverse_frequency", "inverse_sqrt_frequency")


@dataclass(frozen=True)
class DiscreteHeadConfig:
    """NaVILA-class head over STOP / FORWARD / LEFT / RIGHT."""

    chunk_size: int = 1  # predict the next C actions (a_t first); act executes a_t
    # STOP-imbalance remedy (NaVILA rebalances stop and turn samples): class weights in the
    # cross-entropy, "fixed" from ``class_weights`` or computed from the training set's action
    # frequencies; weights are normalised so their frequency-weighted mean is 1.
    rebalance: str = "inverse_sqrt_frequency"
    class_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    label_smoothing: float = 0.0

    def __post_init__(self) -> None:
        if self.chunk_size < 1:
            raise ConfigError(f"backbone.discrete.chunk_size must be >= 1, got {self.chunk_size}")
        if self.rebalance not in REBALANCE:
            raise ConfigError(f"backbone.discrete.rebalance: {self.rebalance!r} is not one of {list(REBALANCE)}")
        if len(self.class_weights) != 4 or any(w < 0 for w in self.class_weights):
            raise ConfigError("backbone.discrete.class_weights must be 4 non-negative numbers (STOP, FORWARD, LEFT, RIGHT)")
        if not 0.0 <= self.label_smoothing < 1.0:
            raise ConfigError(f"backbone.discrete.label_smoothing must be in [0, 1), got {self.label_smoothing}")
