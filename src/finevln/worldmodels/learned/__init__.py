"""The learned world model (``prepare.world_model=learned``): an action-conditioned next-frame
network (``model``), trained on one budget's training demonstrations (``train``, the
``finevln train-world-model`` command), saved as safetensors with the resolution and action
space it serves (``checkpoint``), rolled out as a ``WorldModel`` (``world_model``)."""

from finevln.worldmodels.learned.model import NextFrameNet, WorldModelNetConfig
from finevln.worldmodels.learned.world_model import LearnedWorldModel

__all__ = ["LearnedWorldModel", "NextFrameNet", "WorldModelNetConfig"]
