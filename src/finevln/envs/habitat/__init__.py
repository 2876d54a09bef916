"""Habitat VLN-CE (R2R-CE, RxR-CE) behind the ``ENVS`` table: ``HabitatNavEnv`` over
habitat-sim 0.3.x, imported lazily (``finevln.envs`` imports this package without habitat-sim),
and ``collect`` for expert demonstrations in finevln's LeRobot v2.1 layout.

Written to habitat-sim's and habitat-lab's documented APIs; not run against Habitat on this
project's machines (habitat-sim is conda-only). See docs/habitat.md.
"""

from finevln.envs.habitat.config import (HabitatTaskConfig, HabitatUnavailableError, habitat_sim_available,
                                         require_habitat_sim, task_config)
from finevln.envs.habitat.env import HabitatNavEnv

__all__ = ["HabitatNavEnv", "HabitatTaskConfig", "HabitatUnavailableError", "habitat_sim_available",
           "require_habitat_sim", "task_config"]
