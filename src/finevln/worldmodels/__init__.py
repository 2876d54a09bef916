"""World models for same-scene counterfactual negatives: the ``WorldModel`` protocol
(``base``) and ``WORLD_MODELS``, the one table of world models (name -> class).

Each class is built by ``build_world_model(name, env=..., env_factory=...)``; ``prepare``'s
``world_model: none`` means no counterfactual negatives (phase 2 then uses cross-episode
negatives only) and builds nothing.
"""

from __future__ import annotations

from typing import Any, Callable

from finevln.core.config import ConfigError
from finevln.worldmodels.base import NonFiniteRollout, Rollout, RolloutContext, WorldModel
from finevln.worldmodels.learned import LearnedWorldModel
from finevln.worldmodels.simulator import SimulatorWorldModel

WORLD_MODELS: dict[str, type] = {
    "simulator": SimulatorWorldModel,  # the data set's NavEnv with snapshot / restore
    "learned": LearnedWorldModel,  # finevln train-world-model's video model (checkpoint=DIR), no simulator
}


def build_world_model(name: str, env: Any = None,
                      env_factory: Callable[[tuple[int, int]], Any] | None = None, **options: Any) -> WorldModel:
    """The world model ``name`` over ``env`` (or an env built by ``env_factory((H, W))`` on the
    first rollout, at the demonstrations' resolution); ``options`` go to its constructor (the
    learned model's ``checkpoint=DIR``)."""
    if name not in WORLD_MODELS:
        raise ConfigError(f"world model {name!r} is unknown; known world models: {', '.join(sorted(WORLD_MODELS))}")
    cls = WORLD_MODELS[name]
    if getattr(cls, "needs_env", True) and env is None and env_factory is None:
        raise ValueError(f"the {name} world model needs an environment (make_env of the data root)")
    return cls(env, env_factory=env_factory, **options)


__all__ = ["WORLD_MODELS", "LearnedWorldModel", "NonFiniteRollout", "Rollout", "RolloutContext", "SimulatorWorldModel", "WorldModel", "build_world_model"]
