"""The embedded policies' processor: episode + observation -> the backbone's inputs.

- instruction: MiniLM's uncased WordPiece ids (the vocabulary of the frozen MiniLM word
  embeddings the small VLM reads), truncated to ``backbone.vlm.max_instruction_tokens``;
- frames: the frozen vision tower's patch features X = f_enc(o) (the policies project them;
  f_enc is also FINE's semantic teacher, Sec. Explicit Future Supervision).

Preparation (``finevln prepare``), the in-memory demonstration source and the inference agent
all call this one object, so training and test inputs cannot drift apart.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class SmallVLMProcessor:
    """Satisfies ``finevln.backbones.base.Processor``."""

    name = "embedded"
    tokenizer_identity = "minilm-l6-v2-wordpiece"
    needs_vision_tower = True  # f_enc is the embedded vision tower (tower=)
    required_prepare_fields: dict[str, str] = {}  # what ``finevln prepare`` needs set to build it

    @classmethod
    def from_prepare(cls, config: Any, *, load_tower: Any) -> "SmallVLMProcessor":
        """The processor of an embedded store, from ``PrepareConfig``: f_enc is the pretrained
        vision tower (``load_tower()``, ``prepare.vision_tower``)."""
        return cls(config.max_instruction_tokens, tower=load_tower())

    def __init__(self, max_instruction_tokens: int = 128, *, tokenizer: Any = None, tower: Any = None) -> None:
        if max_instruction_tokens < 1:
            raise ValueError(f"max_instruction_tokens must be >= 1, got {max_instruction_tokens}")
        self.max_instruction_tokens = int(max_instruction_tokens)
        self._tokenizer = tokenizer
        self.tower = tower  # the frozen f_enc; needed only by frame_features

    @property
    def tokenizer(self) -> Any:
        if self._tokenizer is None:
            from finevln.encoders.text import load_tokenizer

            self._tokenizer = load_tokenizer()
        return self._tokenizer

    def instruction_ids(self, instruction: str) -> list[int]:
        """WordPiece ids with [CLS] ... [SEP], at most ``max_instruction_tokens``."""
        return list(self.tokenizer(instruction, truncation=True, max_length=self.max_instruction_tokens)["input_ids"])

    @torch.no_grad()
    def frame_features(self, rgb: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames -> (N, Np, Df) f_enc patch features (once per frame)."""
        if self.tower is None:
            raise RuntimeError("SmallVLMProcessor.frame_features needs the vision tower (tower=...)")
        return self.tower.encode(np.asarray(rgb))

    @property
    def semantic_encoder(self) -> Any:
        """f_enc, the frozen encoder whose patch features are FINE's semantic targets."""
        return self.tower

    @property
    def frame_source(self) -> str:
        """Where the frame features come from, for messages."""
        return f"the vision tower {getattr(self.tower, 'identity', '')}".rstrip()
