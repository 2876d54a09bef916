"""World models for same-scene counterfactual negatives: the ``WorldModel`` protocol
(``base``) and ``WORLD_MODELS``, the one table of world models (name -> class).

Each class is built by ``build_world_model(name, env=..., env_factory=...)``; ``prepare``'s
``world_model: none`` means no counterfactual negatives (phase 2 then uses cross-episode
negatives only) and builds nothing.
"""

from __future__ import annotations

from typing import Any, Callable

from finevln.core.config import ConfigError
from finevln.worldmodels.base import Rollout, RolloutContext, WorldModel
from finevln.worldmodels.simulator import SimulatorWorldModel

WORLD_MODELS: dict[str, type] = {
    "simulator": SimulatorWorldModel,  # the data set's NavEnv with snapshot / restore
}


def build_world_model(name: str, env: Any = None,
                      env_factory: Callable[[tuple[int, int]], Any] | None = None) -> WorldModel:
    """The world model ``name`` over ``env`` (or an env built by ``env_factory((H, W))`` on the
    first rollout, at the demonstrations' resolution)."""
    if name not in WORLD_MODELS:
        raise ConfigError(f"world model {name!r} is unknown; known world models: {', '.join(sorted(WORLD_MODELS))}")
    if env is None and env_factory is None:
        raise ValueError(f"the {name} world model needs an environment (make_env of the data root)")
    return WORLD_MODELS[name](env, env_factory=env_factory)


__all__ = ["WORLD_MODELS", "Rollout", "RolloutContext", "SimulatorWorldModel", "WorldModel", "build_world_model"]
