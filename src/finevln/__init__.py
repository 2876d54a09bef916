"""finevln: FINE (Future-Informed Navigation Encoding) for vision-language navigation.

Subpackages:
    fine       the method (backbone-agnostic PyTorch)
    backbones  the Backbone protocol and policies
    envs       the NavEnv protocol, the embedded MiniWorld benchmark
    data       demonstrations on disk, budgets, preparation of future supervision
    train      the training loop (one process or torchrun)
    eval       rollouts and VLN-CE metrics
    cli        the `finevln` command
"""

from finevln.core.version import __version__

__all__ = ["__version__"]
