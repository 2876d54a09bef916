"""The ``dagger:`` section of the experiment config (docs/dagger.md)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from finevln.core.config import Range


@dataclass(frozen=True)
class DaggerConfig:
    """DAgger with the embedded simulator's expert (VLN-CE's ``*_da.yaml`` recipe, sized for the
    embedded benchmark). ``rounds = 0`` (the default) is no DAgger: ``finevln train`` trains on
    the demonstrations exactly as without this section."""

    # rounds after round 0 (round 0 = the budget's demonstrations only); each rolls the current
    # policy through the budget's training episodes and trains on everything gathered so far
    rounds: Annotated[int, Range(ge=0, hint="0 = no DAgger")] = 0
    # round i acts with the expert with probability beta ** i at every step (VLN-CE: 0.75)
    beta: Annotated[float, Range(ge=0, le=1, hint="round i acts with the expert with probability beta ** i")] = 0.75
    # optimisation steps of each round after round 0; 0 = as many as round 0 took (the same for
    # every method within a budget: it depends on the data, never on the method)
    updates_per_round: Annotated[int, Range(ge=0, hint="0 = round 0's update count")] = 0
    # "sample": the learner's action is drawn from its policy (VLN-CE), seeded per (round,
    # episode); "greedy": its argmax (the discrete head) / its mean-free flow sample and stop
    # threshold (the continuous head), as at evaluation
    learner: Literal["sample", "greedy"] = "sample"
    # an episode ends after at most ceil(max_steps_factor x its demonstration's frames) frames
    # (and never beyond the env's step limit), so a lost learner adds a bounded amount of wandering
    max_steps_factor: Annotated[float, Range(ge=1, hint="episodes may run to this multiple of their demonstration's "
                                                        "length")] = 2.0

    @property
    def enabled(self) -> bool:
        return self.rounds > 0

    def expert_probability(self, round_index: int) -> float:
        """beta ** i: round 0 is the demonstrations (the expert everywhere)."""
        return float(self.beta) ** int(round_index)
