"""The ``grounding:`` section of an experiment: the embedded backbones' pretraining on
grounding questions (``finevln pretrain-vlm``) and the optional co-training loss during
navigation. Neither uses demonstrations: the questions are about random views of the
TRAINING houses answered from simulator ground truth, so they count against no budget and are
the same for every budget, method and seed."""

from __future__ import annotations

from dataclasses import dataclass

from finevln.core.config import ConfigError
from finevln.qa_pretraining.questions import QUESTION_TYPES

# Fields that define the pretrained checkpoint (its cache key); the others only say how a
# navigation run uses it.
PRETRAIN_FIELDS = ("question_types", "train_pairs", "val_pairs", "history_prob", "min_pixels", "steps", "batch_size",
                   "lr", "warmup_steps", "weight_decay", "seed")


@dataclass(frozen=True)
class GroundingConfig:
    # start the embedded backbone's VLM (text projection, projector, type embeddings, queries,
    # language model) from the grounding-pretrained checkpoint; it is built on first use and
    # cached under <data.root>/pretrained_vlm/<key>/ (key: training houses, vision tower, VLM
    # config, these fields)
    pretrain: bool = False
    checkpoint: str = ""  # an explicit pretrained checkpoint directory ("" = the cached one); refused if it differs
    question_types: tuple[str, ...] = QUESTION_TYPES
    train_pairs: int = 6000  # view pairs (history frame A, current frame B) in the training houses
    val_pairs: int = 600  # held-out pairs in the val_unseen houses (accuracy only; never trained on)
    history_prob: float = 0.5  # share of single-view questions whose context also holds A (turn: always)
    min_pixels: int = 20  # pixels of an entity in B for it to count as "in view"
    # share of training view pairs whose current frame B faces a named entity of its room (0 = random headings, a quarter
    # facing a doorway: then most exist / where questions are about objects out of view)
    object_view_prob: float = 0.0
    steps: int = 2500
    batch_size: int = 32
    lr: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 0.01
    seed: int = 0
    ckpt_every: int = 250
    # during navigation: L += cotrain_weight * CE(answers) on cotrain_batch questions a step, from
    # the same training-house question bank (identical for baseline and FINE); 0 = off
    cotrain_weight: float = 0.0
    cotrain_batch: int = 32

    def __post_init__(self) -> None:
        def bad(name: str, msg: str) -> None:
            raise ConfigError(f"grounding.{name}: {msg}")

        unknown = [q for q in self.question_types if q not in QUESTION_TYPES]
        if unknown or not self.question_types:
            bad("question_types", f"{list(self.question_types)} must be a non-empty subset of {list(QUESTION_TYPES)}")
        for name in ("train_pairs", "steps", "batch_size", "min_pixels", "ckpt_every", "cotrain_batch"):
            if getattr(self, name) < 1:
                bad(name, f"must be >= 1, got {getattr(self, name)}")
        if self.val_pairs < 0 or self.warmup_steps < 0:
            bad("val_pairs", "val_pairs and warmup_steps must be >= 0")
        if not 0.0 <= self.object_view_prob <= 1.0:
            bad("object_view_prob", f"must be in [0, 1], got {self.object_view_prob}")
        if not 0.0 <= self.history_prob <= 1.0:
            bad("history_prob", f"must be in [0, 1], got {self.history_prob}")
        if not self.lr > 0 or self.weight_decay < 0:
            bad("lr", "lr must be > 0 and weight_decay >= 0")
        if self.cotrain_weight < 0:
            bad("cotrain_weight", f"must be >= 0 (0 = no co-training), got {self.cotrain_weight}")

    @property
    def used(self) -> bool:
        return self.pretrain or self.cotrain_weight > 0
