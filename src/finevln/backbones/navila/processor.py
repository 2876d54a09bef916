"""The NaVILA processor: episode + observation -> the backbone's inputs.

- prompt: NaVILA's navigation question in VILA's ``llama_3`` conversation template (its
  ``llava/eval/run_navigation.py`` and ``evaluation/vlnce_baselines/navila_trainer.py``; the
  template in ``llava/conversation.py``), with T history frames (``backbone.vlm.history_frames``,
  NaVILA: 7) and the current frame, each an ``<image>`` followed by "\\n". Its image-token layout
  is VILA's ``tokenizer_image_token`` (``llava/mm_utils.py``): the prompt is cut at every
  ``<image>``, each piece tokenised on its own with the tokenizer's special tokens, the leading
  BOS dropped from every piece but the first (the first keeps it, and the template's literal
  ``<|begin_of_text|>`` follows it, as in NaVILA), and each ``<image>`` becomes the frame's
  projected tokens. The instruction is the one piece tokenised apart (its ids are stored per
  episode); with Llama-3's BPE an instruction ending in punctuation can tokenise a closing ``."``
  differently than inside NaVILA's single piece.
- frames: a raw frame is resized to the vision tower's ``image_size`` (384) with PIL's default
  (bicubic) filter, as VILA's ``image_aspect_ratio: resize``, then normalised by the saved
  ``SiglipImageProcessor`` (mean = std = 0.5); f_enc = the frozen SigLIP embeddings + its first
  layers up to ``mm_vision_select_layer`` (-2) less ``tuned_vision_layers``, with no
  post-layernorm: (N, 27 * 27, 1152) row-major on the 27 x 27 patch grid for so400m/14 at 384 px.
  The backbone applies the tuned layers and the ``mlp_downsample`` projector, so V_t =
  projector(f_enc(o_t)) are NaVILA's visual tokens.

``finevln prepare`` builds it from ``prepare.navila`` (``prepare.processor=navila``); the agent and
the in-memory data source build it from ``backbone.navila`` with no embedded tower.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
import torch

from finevln.backbones.base import FrameEncoder, TokenizerText

SYSTEM = ("<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\nYou are a helpful language and vision "
          "assistant. You are able to understand the visual content that the user provides, and assist the user "
          "with a variety of tasks using natural language.<|eot_id|>")
USER = "<|start_header_id|>user<|end_header_id|>\n\n"
ASSISTANT = "<|start_header_id|>assistant<|end_header_id|>\n\n"
EOT = "<|eot_id|>"  # llama_3's sep: ends the user turn; generation stops on it
END_OF_TEXT = "<|end_of_text|>"  # llama_3's sep2: ends the trained answer
QUESTION = (
    "Imagine you are a robot programmed for navigation tasks. You have been given a video of historical "
    "observations ",  # then T x "<image>\n"
    ", and current observation ",  # then "<image>\n"
    ". Your assigned task is: \"",  # then the instruction
    "\" Analyze this series of images to decide your next action, which could be turning left or right by a "
    "specific degree, moving forward a certain distance, or stop if the task is completed.",
)


def navila_prompt(instruction: str, history_frames: int) -> str:
    """NaVILA's whole prompt with ``<image>`` placeholders (the reference the segments cut)."""
    intro, before_current, before_task, after_task = QUESTION
    question = (intro + "<image>\n" * history_frames + before_current + "<image>\n" + before_task + instruction
                + after_task)
    return SYSTEM + USER + question + EOT + ASSISTANT


class NavilaProcessor(TokenizerText):
    """Satisfies ``finevln.backbones.base.Processor``."""

    name = "navila"
    needs_vision_tower = False  # f_enc: the checkpoint's own frozen SigLIP layers
    required_prepare_fields = {"navila.model_dir": "a local NaVILA / VILA checkpoint folder (config.json, llm/, "
                                                   "vision_tower/, mm_projector/) whose tokenizer and frozen vision "
                                                   "tower make the store (--model-dir DIR; nothing is downloaded)"}

    @classmethod
    def from_prepare(cls, config: Any, *, load_tower: Any = None) -> "NavilaProcessor":
        """The processor of a store for the NaVILA backbone, from ``PrepareConfig`` (``prepare.navila``
        and ``prepare.max_instruction_tokens``); the embedded tower (``load_tower``) is not read."""
        n = config.navila
        return cls(n.model_dir, config.max_instruction_tokens, tuned_vision_layers=n.tuned_vision_layers,
                   device=n.device)

    def __init__(self, model_dir: str | Path, max_instruction_tokens: int = 128, *, tuned_vision_layers: int = 0,
                 tokenizer: Any = None, tower: Any = None, device: str = "cpu") -> None:
        from finevln.backbones.navila.loading import checkpoint_configs, select_layer_depth
        from finevln.backbones.qwen2_5_vl.processor import file_identity

        self.configs = checkpoint_configs(model_dir)
        self.model_dir = Path(model_dir)
        self.max_instruction_tokens = int(max_instruction_tokens)
        selected = select_layer_depth(self.configs)
        if tuned_vision_layers > selected:
            raise ValueError(f"backbone.navila.tuned_vision_layers={tuned_vision_layers}: {self.model_dir}'s selected "
                             f"vision feature (mm_vision_select_layer) is after {selected} layers")
        self.depth = selected - int(tuned_vision_layers)  # f_enc: embeddings + this many SigLIP layers
        if tokenizer is None:
            from transformers import AutoTokenizer

            tokenizer = AutoTokenizer.from_pretrained(str(self.model_dir / "llm"), local_files_only=True)
        self.tokenizer = tokenizer
        tok_file = self.model_dir / "llm" / "tokenizer.json"
        if not tok_file.is_file():
            tok_file = self.model_dir / "llm" / "tokenizer_config.json"
        self.tokenizer_identity = f"navila-tokenizer@{file_identity(tok_file)}"
        self.tower = tower
        self.device = device
        self._vision: Any = None
        self._vision_identity: str | None = None

    # --- text -----------------------------------------------------------------------------------
    def piece_ids(self, pieces: list[str]) -> list[list[int]]:
        """VILA's ``tokenizer_image_token`` over the pieces between ``<image>`` placeholders: each
        tokenised with special tokens; the BOS the first one starts with is dropped from the others."""
        ids = [list(self.tokenizer(p)["input_ids"]) for p in pieces]
        bos = self.tokenizer.bos_token_id
        offset = 1 if ids and ids[0] and bos is not None and ids[0][0] == bos else 0
        return [ids[0]] + [x[offset:] for x in ids[1:]]

    def prompt_segments(self) -> dict[str, list[int]]:
        """Token ids of the fixed text around the frames and instruction: ``intro`` (before the
        first history frame), ``between`` (after each history frame but the last), ``before_current``,
        ``before_task`` (after the current frame, up to the instruction), ``after_task``."""
        intro, before_current, before_task, after_task = QUESTION
        first, between, current, task = self.piece_ids([SYSTEM + USER + intro, "\n", "\n" + before_current,
                                                        "\n" + before_task])
        return {"intro": first, "between": between, "before_current": current, "before_task": task,
                "after_task": self.text_ids(after_task + EOT + ASSISTANT)}

    # --- frames ---------------------------------------------------------------------------------
    @property
    def side(self) -> int:
        return int(self.configs["vision"].image_size)

    @property
    def grid_hw(self) -> tuple[int, int]:
        """The SigLIP patch grid (``image_size / patch_size`` each way: 27 x 27 for so400m/14 at 384 px)."""
        n = self.side // int(self.configs["vision"].patch_size)
        return (n, n)

    @property
    def feature_dim(self) -> int:
        return int(self.configs["vision"].hidden_size)

    def _vision_encoder(self):
        if self._vision is None:
            from finevln.backbones.navila.loading import load_vision_tower

            vision, self._vision_identity = load_vision_tower(self.model_dir, self.depth, with_identity=True)
            self._vision = vision.to(self.device)
        return self._vision

    @property
    def vision_identity(self) -> str:
        """``navila-vision@<SHA-256 of the tower's weights>:<side>px:<layers>`` (reads the weights once)."""
        self._vision_encoder()
        return f"navila-vision@{self._vision_identity}:{self.side}px:{self.depth}layers"

    @functools.cached_property
    def _image_processor(self) -> Any:
        from transformers import SiglipImageProcessorPil

        folder = self.model_dir / "vision_tower"
        if (folder / "preprocessor_config.json").is_file():
            return SiglipImageProcessorPil.from_pretrained(str(folder), local_files_only=True)
        return SiglipImageProcessorPil(size={"height": self.side, "width": self.side})

    def pixel_values(self, rgb: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, 3, side, side) float32, as VILA's ``process_images`` (resize)."""
        from PIL import Image

        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"frames must be (N, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        images = [Image.fromarray(f).resize((self.side, self.side)) for f in rgb]
        return self._image_processor(images=images, return_tensors="pt")["pixel_values"].float()

    @torch.no_grad()
    def frame_features(self, rgb: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames -> (N, Np, Df) f_enc patch features, row-major on the patch grid."""
        if self.tower is not None:
            return self.tower.encode(np.asarray(rgb))
        from finevln.backbones.navila.loading import siglip_hidden_state

        vision = self._vision_encoder()
        return siglip_hidden_state(vision, self.pixel_values(rgb).to(self.device)).float()

    @property
    def frame_source(self) -> str:
        if self.tower is not None:
            return f"the vision tower {getattr(self.tower, 'identity', '')}".rstrip()
        return (f"the vision tower of {self.model_dir} (backbone.navila.model_dir) at {self.side} px, "
                f"{self.depth} layers")

    @property
    def semantic_encoder(self) -> Any:
        return self.tower if self.tower is not None else FrameEncoder(self)
