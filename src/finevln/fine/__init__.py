"""FINE (Future-Informed Navigation Encoding), backbone-agnostic PyTorch.

Attach ``FineModule`` to a backbone: it makes the S + 1 extra tokens (Eqs. (slots),
(explicit_init), (implicit_init)), the token-isolation mask, and the two auxiliary losses
(Eqs. (lexp), (infonce)); ``loss_weights`` gives the two-phase schedule of Eq. (total);
``export_for_inference`` strips everything training-only.
"""

from finevln.fine.config import FineConfig
from finevln.fine.geometry import patch_boxes, sinusoidal_box_encoding
from finevln.fine.losses import explicit_loss, implicit_infonce, infonce_negative_mask
from finevln.fine.mask import for_multihead_attention, isolation_mask
from finevln.fine.module import FineInference, FineModule
from finevln.fine.schedule import LossWeights, loss_weights, uses_counterfactuals
from finevln.fine.slots import pack_landmarks

__all__ = [
    "FineConfig",
    "FineInference",
    "FineModule",
    "LossWeights",
    "explicit_loss",
    "for_multihead_attention",
    "implicit_infonce",
    "infonce_negative_mask",
    "isolation_mask",
    "loss_weights",
    "pack_landmarks",
    "patch_boxes",
    "sinusoidal_box_encoding",
    "uses_counterfactuals",
]
