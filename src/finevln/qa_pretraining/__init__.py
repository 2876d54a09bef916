"""Grounding pretraining of the embedded backbones (the paper's "pretrained VLM" stage).

``questions`` asks navigation questions about view pairs and answers them from simulator
ground truth; ``bank`` renders and caches them with their f_enc features; ``model`` is the
temporary answer head over the head-query states; ``pretrain`` is ``finevln pretrain-vlm``
(cached per config, resumable) and the checked loading into a policy; ``probe`` measures how
much grounding a trained policy's query state still holds.

Layer: above ``backbones`` (it builds and trains their small VLM), below ``prepare`` and
``train`` (the training loop loads the checkpoint and co-trains on the bank).
"""

from finevln.qa_pretraining.config import GroundingConfig
from finevln.qa_pretraining.questions import ANSWERS, QUESTION_TYPES, TYPE_ANSWERS

__all__ = ["ANSWERS", "GroundingConfig", "QUESTION_TYPES", "TYPE_ANSWERS"]
