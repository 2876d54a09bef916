"""Navigation environments: the ``NavEnv`` protocol (``base``) and ``ENVS``, the one table of
environments (name -> class). ``make_env`` builds one by name for every caller (the evaluator,
preparation's simulator world model, the vision tower's views, the generator).

- ``miniworld``: the embedded benchmark (``envs/miniworld/``: procedural MiniWorld houses,
  their shortest-path expert, instruction generator, random views and generator).
- ``habitat``: R2R-CE / RxR-CE on Matterport3D scenes over habitat-sim 0.3.x (``envs/habitat/``;
  habitat-sim is imported when the first env is built, with an install hint when missing).

Importing this package does not start OpenGL nor import habitat-sim; the first env does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from finevln.core.config import ConfigError, OneOf
from finevln.envs.base import NavEnv
from finevln.envs.habitat.env import HabitatNavEnv
from finevln.envs.miniworld.env import MiniWorldNavEnv

ENVS: dict[str, type] = {
    "miniworld": MiniWorldNavEnv,  # the embedded benchmark (offline, EGL)
    "habitat": HabitatNavEnv,  # R2R-CE / RxR-CE (habitat-sim 0.3.x from conda; needs --scenes)
}


@dataclass(frozen=True)
class EnvSection:
    """The ``env:`` section of an experiment config: which environment evaluates the policy."""

    name: Annotated[str, OneOf(ENVS, "environments")] = "miniworld"  # a key of ENVS


def make_env(data_root: str | Path | None = None, *, name: str = "miniworld", **kwargs: Any) -> NavEnv:
    """An environment of ``ENVS[name]`` over the episodes and scenes under ``data_root``;
    ``kwargs`` are the env's own options (e.g. ``width``, ``height``, ``max_steps``)."""
    if name not in ENVS:
        raise ConfigError(f"unknown environment {name!r}; known environments: {', '.join(sorted(ENVS))}")
    return ENVS[name].from_data_root(data_root, **kwargs)


__all__ = ["ENVS", "EnvSection", "NavEnv", "make_env"]
