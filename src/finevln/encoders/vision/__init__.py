"""The frozen vision tower of the embedded default (policy visual encoder and semantic
teacher f_enc) and its pretraining on random views of the training houses."""

from finevln.encoders.vision.pretrain import PretrainConfig, patch_targets, pretrain_tower
from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig, load_vision_tower, tower_identity

__all__ = ["PretrainConfig", "VisionTower", "VisionTowerConfig", "ensure_vision_tower", "load_vision_tower",
           "patch_targets", "pretrain_tower", "tower_identity"]


def ensure_vision_tower(*args, **kwargs):
    """See ``finevln.encoders.vision.views.ensure_vision_tower`` (imported lazily: it needs the simulator)."""
    from finevln.encoders.vision.views import ensure_vision_tower as ensure

    return ensure(*args, **kwargs)
