"""The Qwen2.5-VL processor: episode + observation -> the backbone's inputs.

- instruction: the model directory's own tokenizer (no special tokens; the chat prompt around it
  is built by the backbone from ``prompt_segments``), truncated to ``max_instruction_tokens``;
- frames: f_enc = the model's own frozen vision encoder (patch embedding + vision blocks, no
  merger), run once per frame like the embedded tower: a raw frame is resized to
  ``image_size`` rounded to a multiple of 28 (384 -> 392 px, a 28 x 28 patch grid, 784 patches of
  width 1280 for the 7B model), normalised and patched by transformers' Qwen2-VL image
  processor, and encoded; the output is laid out row-major on the patch grid (the grid FINE's
  boxes map onto). The backbone applies the (trainable) merger to these features, so V_t =
  merger(f_enc(o_t)) are exactly the model's visual tokens after the merger.

``finevln prepare`` builds it from ``prepare.qwen`` (``from_prepare``; ``prepare.processor=qwen2_5_vl``)
and stores these f_enc features, which are then both the policy's frame input and FINE's semantic
targets (``semantic_encoder``: ``encode(rgb)``, ``grid_hw``, ``feature_dim`` and ``identity``, the
vision weights' SHA-256 and the resize, recorded in the store and checked at train start).

The agent (``finevln eval``, ``finevln serve``, an export) and the in-memory demonstration source
build this processor from ``backbone.qwen`` (``model_dir``, ``image_size``, ``max_pixels``) and no
embedded vision tower (``needs_vision_tower = False``), so a Qwen2.5-VL policy is run on the frame
features it was trained on. With ``tower=`` (an embedded ``VisionTower``, a programmatic option for
tests) the processor reads that tower's features instead; no training data source does that.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from finevln.backbones.base import FrameEncoder, TokenizerText

MERGE_FACTOR = 28  # patch 14 x spatial merge 2

# The chat prompts (docs/qwen2_5_vl.md). {frames} = the history frames' image blocks.
PROMPTS = {
    # NaVILA's question (7 history frames + current there; backbone.vlm.history_frames here)
    "navila": (
        "Imagine you are a robot programmed for navigation tasks. You have been given a video of historical "
        "observations ",
        ", and current observation ",
        ". Your assigned task is: \"",
        "\" Analyze this series of images to decide your next action, which could be turning left or right by a "
        "specific degree, moving forward a certain distance, or stop if the task is completed.",
    ),
    # InternVLA-N1 System 2's shape: history, current frame, instruction, then the latent queries
    "internvla": (
        "You are an autonomous navigation assistant. These are your historical observations: ",
        ". This is your current observation: ",
        ". Your task is to: ",
        ". Decide where to go next.",
    ),
}
SYSTEM = "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n"
ASSISTANT = "<|im_end|>\n<|im_start|>assistant\n"


def resized_side(image_size: int) -> int:
    return max(MERGE_FACTOR, int(round(image_size / MERGE_FACTOR)) * MERGE_FACTOR)


def check_image_size(image_size: int, max_pixels: int) -> int:
    side = resized_side(image_size)
    if side * side > max_pixels:
        raise ValueError(f"backbone.qwen.image_size={image_size} resizes frames to {side}x{side} = {side * side} "
                         f"pixels, more than the processor's limit backbone.qwen.max_pixels={max_pixels}")
    return side


def file_identity(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


class QwenVLProcessor(TokenizerText):
    """Satisfies ``finevln.backbones.base.Processor``."""

    name = "qwen2_5_vl"
    needs_vision_tower = False  # f_enc: the model directory's own frozen vision blocks
    # what ``finevln prepare`` needs set to build it (``PrepareConfig`` checks it): dotted field -> hint
    required_prepare_fields = {"qwen.model_dir": "a local Qwen2.5-VL directory in the Hugging Face layout whose "
                                                 "tokenizer and frozen vision encoder make the store (--model-dir DIR; "
                                                 "nothing is downloaded)"}

    @classmethod
    def from_prepare(cls, config: Any, *, load_tower: Any = None) -> "QwenVLProcessor":
        """The processor of a store for the Qwen2.5-VL backbones, from ``PrepareConfig``
        (``prepare.qwen`` and ``prepare.max_instruction_tokens``); f_enc is the model's own vision
        encoder, so the embedded tower (``load_tower``) is not read."""
        q = config.qwen
        if not Path(q.model_dir).is_dir():
            raise FileNotFoundError(f"prepare.qwen.model_dir={q.model_dir!r} is not a directory (a local Qwen2.5-VL "
                                    "directory in the Hugging Face layout; nothing is downloaded)")
        return cls(q.model_dir, config.max_instruction_tokens, image_size=q.image_size, max_pixels=q.max_pixels,
                   device=q.device)

    def __init__(self, model_dir: str | Path, max_instruction_tokens: int = 128, *, prompt: str = "navila",
                 image_size: int = 384, max_pixels: int = 313600, tokenizer: Any = None, tower: Any = None,
                 device: str = "cpu") -> None:
        from finevln.backbones.qwen2_5_vl.loading import check_model_dir

        self.model_dir = check_model_dir(model_dir)
        self.max_instruction_tokens = int(max_instruction_tokens)
        self.prompt = prompt
        self.side = check_image_size(image_size, max_pixels)
        self.max_pixels = int(max_pixels)
        if tokenizer is None:
            from transformers import AutoTokenizer

            tokenizer = AutoTokenizer.from_pretrained(str(self.model_dir), local_files_only=True)
        self.tokenizer = tokenizer
        self.tokenizer_identity = f"qwen2_5_vl-tokenizer@{file_identity(self.model_dir / 'tokenizer.json')}"
        self.tower = tower
        self.device = device  # of the vision encoder (features come back on it)
        self._vision: Any = None
        self._vision_identity: str | None = None

    def prompt_segments(self) -> dict[str, list[int]]:
        """Token ids of the fixed text around the frames and instruction."""
        intro, before_current, before_task, after_task = PROMPTS[self.prompt]
        return {"intro": self.text_ids(SYSTEM + intro), "before_current": self.text_ids(before_current),
                "before_task": self.text_ids(before_task), "after_task": self.text_ids(after_task + ASSISTANT)}

    # --- frames ---------------------------------------------------------------------------------
    def _vision_encoder(self):
        if self._vision is None:
            from finevln.backbones.qwen2_5_vl.loading import load_vision_encoder

            vision, self._vision_identity = load_vision_encoder(self.model_dir, with_identity=True)
            self._vision = vision.to(self.device)
        return self._vision

    @functools.cached_property
    def _vision_config(self) -> Any:
        from finevln.backbones.qwen2_5_vl.loading import vision_config

        return vision_config(self.model_dir)

    @property
    def grid_hw(self) -> tuple[int, int]:
        """The patch grid of the model's own f_enc (``side / patch_size`` each way: 28 x 28 at 392 px)."""
        n = self.side // int(self._vision_config.patch_size)
        return (n, n)

    @property
    def feature_dim(self) -> int:
        """The width of the model's own f_enc (the vision blocks' output, before the merger: 1280 for 7B)."""
        return int(self._vision_config.hidden_size)

    @property
    def vision_identity(self) -> str:
        """``qwen2_5_vl-vision@<SHA-256 of the vision blocks' weights>:<side>px`` (reads the weights once)."""
        self._vision_encoder()
        return f"qwen2_5_vl-vision@{self._vision_identity}:{self.side}px"

    def pixel_patches(self, rgb: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, H, W, 3) uint8 -> (pixel_values (N * Np, 1176), image_grid_thw (N, 3)) at ``side`` px."""
        from PIL import Image
        from transformers import Qwen2VLImageProcessorPil

        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"frames must be (N, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        images = [Image.fromarray(f).resize((self.side, self.side), Image.BICUBIC) for f in rgb]
        proc = Qwen2VLImageProcessorPil(min_pixels=MERGE_FACTOR ** 2, max_pixels=self.max_pixels)
        out = proc(images=images, do_resize=False, return_tensors="pt")
        return out["pixel_values"], out["image_grid_thw"]

    @torch.no_grad()
    def frame_features(self, rgb: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames -> (N, Np, Df) f_enc patch features, row-major on the patch grid."""
        if self.tower is not None:
            return self.tower.encode(np.asarray(rgb))
        vision = self._vision_encoder()
        pixels, grid = self.pixel_patches(rgb)
        return vision_patch_features(vision, pixels, grid)

    @property
    def frame_source(self) -> str:
        """Where the frame features come from, for messages."""
        if self.tower is not None:
            return f"the vision tower {getattr(self.tower, 'identity', '')}".rstrip()
        return f"the vision encoder of {self.model_dir} (backbone.qwen.model_dir) at {self.side} px"

    @property
    def semantic_encoder(self) -> Any:
        """f_enc as a frame encoder: the embedded tower given as ``tower=``, else the model's own
        vision encoder (``FrameEncoder``: ``encode(rgb)``, ``grid_hw``, ``feature_dim``, ``identity``)."""
        return self.tower if self.tower is not None else FrameEncoder(self)


@torch.no_grad()
def vision_patch_features(vision: Any, pixels: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Qwen2.5-VL's vision blocks' output (before the merger) for N images of one size, reordered
    from the tower's window order to row-major (N, gh * gw, D)."""
    from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import get_vision_window_index

    cfg = vision.config
    m = cfg.spatial_merge_size
    device = next(vision.parameters()).device
    out = vision(pixels.to(device, next(vision.parameters()).dtype), grid_thw=grid.to(device))
    hidden = out.last_hidden_state  # (N * Np, D) in window order, in units of m*m merge groups
    window_index, _ = get_vision_window_index(grid, m, cfg.window_size, cfg.patch_size)
    groups = hidden.view(-1, m * m, hidden.shape[-1])[torch.argsort(window_index.to(device))]
    n = grid.shape[0]
    gh, gw = int(grid[0, 1]), int(grid[0, 2])
    # merge-group order (gh/m, gw/m, m, m) -> row-major (gh, gw)
    x = groups.view(n, gh // m, gw // m, m, m, -1).permute(0, 1, 3, 2, 4, 5).reshape(n, gh * gw, -1)
    return x.float()
