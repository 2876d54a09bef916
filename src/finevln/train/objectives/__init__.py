"""The objectives a run trains, by name: the one table, and which of them a config uses.

Adding an objective: a module here with a class that follows ``base.Objective`` (usually a
subclass of ``base.ObjectiveBase``), an entry in ``OBJECTIVES``, and a line in
``objective_names`` saying when a config uses it (docs/adding_an_objective.md). The training
loop does not change.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from finevln.core.config import ConfigError
from finevln.train.objectives.base import Objective, ObjectiveBase, ObjectiveSetup, StepContext, clip_limit
from finevln.train.objectives.fine import FineObjective
from finevln.train.objectives.grounding import GroundingCoTraining, start_from_pretrained

if TYPE_CHECKING:
    from finevln.backbones.policy import FinePolicy
    from finevln.train.config import ExperimentConfig

__all__ = ["OBJECTIVES", "Objective", "ObjectiveBase", "ObjectiveSetup", "StepContext", "build_objectives", "clip_limit",
           "objective_names", "objective_states", "parameter_groups", "start_from_pretrained"]

OBJECTIVES: dict[str, type] = {
    "fine": FineObjective,  # Eq. (total), every run (the baseline and the control: w_e = w_i = 0)
    "grounding_cotrain": GroundingCoTraining,  # grounding.cotrain_weight > 0
}


def objective_names(cfg: "ExperimentConfig") -> list[str]:
    """The objectives ``cfg`` trains, in the order their terms are summed and their hooks run."""
    names = ["fine"]
    if cfg.grounding.cotrain_weight > 0:
        names.append("grounding_cotrain")
    return names


def build_objectives(policy: "FinePolicy", setup: ObjectiveSetup, names: list[str] | None = None) -> list[Objective]:
    """The objectives ``names`` (default: ``objective_names(setup.cfg)``), built for ``policy``
    (after it is on its device, and sharded under FSDP: the hooks see its parameters as the
    optimiser does). An unknown name is refused, listing the known ones."""
    names = objective_names(setup.cfg) if names is None else names
    for name in names:
        if name not in OBJECTIVES:
            raise ConfigError(f"unknown objective {name!r}; known objectives: {', '.join(OBJECTIVES)}")
    return [OBJECTIVES[name](policy, setup) for name in names]


def parameter_groups(objectives: list[Objective]) -> dict[str, tuple[float, list[Any]]]:
    """The objectives' optimiser groups (``build_optimizer``'s ``extra``), in objective order."""
    groups: dict[str, tuple[float, list[Any]]] = {}
    for objective in objectives:
        groups.update(objective.parameter_groups())
    return groups


def objective_states(rank_state: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Each objective's saved state, by name, from a checkpoint's per-rank state; a state written
    before objectives kept their own holds the co-training's answer head as ``qa_head``."""
    if "objectives" in rank_state:
        return rank_state["objectives"]
    return {"grounding_cotrain": {"head": rank_state["qa_head"]}} if "qa_head" in rank_state else {}
