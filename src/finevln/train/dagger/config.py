"""The ``dagger:`` section of the experiment config (docs/dagger.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from finevln.core.config import ConfigError

LEARNER_ACTIONS = ("sample", "greedy")


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger with the embedded simulator's expert (VLN-CE's ``*_da.yaml`` recipe, sized for the
    embedded benchmark). ``rounds = 0`` (the default) is no DAgger: ``finevln train`` trains on
    the demonstrations exactly as without this section."""

    # rounds after round 0 (round 0 = the budget's demonstrations only); each rolls the current
    # policy through the budget's training episodes and trains on everything gathered so far
    rounds: int = 0
    # round i acts with the expert with probability beta ** i at every step (VLN-CE: 0.75)
    beta: float = 0.75
    # optimisation steps of each round after round 0; 0 = as many as round 0 took (the same for
    # every method within a budget: it depends on the data, never on the method)
    updates_per_round: int = 0
    # "sample": the learner's action is drawn from its policy (VLN-CE), seeded per (round,
    # episode); "greedy": its argmax (the discrete head) / its mean-free flow sample and stop
    # threshold (the continuous head), as at evaluation
    learner: str = "sample"
    # an episode ends after at most ceil(max_steps_factor x its demonstration's frames) frames
    # (and never beyond the env's step limit), so a lost learner adds a bounded amount of wandering
    max_steps_factor: float = 2.0

    def __post_init__(self) -> None:
        if self.rounds < 0:
            raise ConfigError(f"dagger.rounds: must be >= 0 (0 = no DAgger), got {self.rounds}")
        if not 0.0 <= self.beta <= 1.0 or math.isnan(self.beta):
            raise ConfigError(f"dagger.beta: must be in [0, 1] (round i acts with the expert with probability "
                              f"beta ** i), got {self.beta}")
        if self.updates_per_round < 0:
            raise ConfigError(f"dagger.updates_per_round: must be >= 0 (0 = round 0's update count), got "
                              f"{self.updates_per_round}")
        if self.learner not in LEARNER_ACTIONS:
            raise ConfigError(f"dagger.learner: {self.learner!r} is not one of {list(LEARNER_ACTIONS)}")
        if not self.max_steps_factor >= 1.0:
            raise ConfigError(f"dagger.max_steps_factor: must be >= 1 (episodes may run to this multiple of their "
                              f"demonstration's length), got {self.max_steps_factor}")

    @property
    def enabled(self) -> bool:
        return self.rounds > 0

    def expert_probability(self, round_index: int) -> float:
        """beta ** i: round 0 is the demonstrations (the expert everywhere)."""
        return float(self.beta) ** int(round_index)
