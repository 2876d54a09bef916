"""The ``grounding:`` section of an experiment: the embedded backbones' pretraining on
grounding questions (``finevln pretrain-vlm``) and the optional co-training loss during
navigation. Neither uses demonstrations: the questions are about random views of the
TRAINING houses answered from simulator ground truth, so they count against no budget and are
the same for every budget, method and seed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from finevln.core.config import Fraction, NonEmpty, NonNegFloat, NonNegInt, PosFloat, PosInt, Range
from finevln.qa_pretraining.questions import QUESTION_TYPES

# Fields that define the pretrained checkpoint (its cache key); the others only say how a
# navigation run uses it.
PRETRAIN_FIELDS = ("question_types", "train_pairs", "val_pairs", "history_prob", "min_pixels", "object_view_prob",
                   "steps", "batch_size", "lr", "warmup_steps", "weight_decay", "seed")
# The backbones whose small VLM is pretrained here (a real VLM comes pretrained).
EMBEDDED_BACKBONES = ("discrete", "continuous")


@dataclass(frozen=True)
class GroundingConfig:
    # start the embedded backbone's VLM (text projection, projector, type embeddings, queries,
    # language model) from the grounding-pretrained checkpoint; it is built on first use and
    # cached under <data.root>/pretrained_vlm/<key>/ (key: training houses, vision tower, VLM
    # config, these fields)
    pretrain: bool = False
    checkpoint: str = ""  # an explicit pretrained checkpoint directory ("" = the cached one); refused if it differs
    question_types: Annotated[tuple[Literal[QUESTION_TYPES], ...], NonEmpty()] = QUESTION_TYPES  # a subset of QUESTION_TYPES
    train_pairs: PosInt = 6000  # view pairs (history frame A, current frame B) in the training houses
    val_pairs: NonNegInt = 600  # held-out pairs in the val_unseen houses (accuracy only; never trained on)
    history_prob: Fraction = 0.5  # share of single-view questions whose context also holds A (turn: always)
    min_pixels: PosInt = 20  # pixels of an entity in B for it to count as "in view"
    # share of training view pairs whose current frame B faces a named entity of its room (0 = random headings, a quarter
    # facing a doorway: then most exist / where questions are about objects out of view)
    object_view_prob: Fraction = 0.0
    steps: PosInt = 2500
    batch_size: PosInt = 32
    lr: PosFloat = 1e-3
    warmup_steps: NonNegInt = 100
    weight_decay: NonNegFloat = 0.01
    seed: int = 0
    ckpt_every: PosInt = 250
    # during navigation: L += cotrain_weight * CE(answers) on cotrain_batch questions a step, from
    # the same training-house question bank (identical for baseline and FINE); 0 = off
    cotrain_weight: Annotated[float, Range(ge=0, hint="0 = no co-training")] = 0.0
    cotrain_batch: PosInt = 32

    @property
    def used(self) -> bool:
        return self.pretrain or self.cotrain_weight > 0
