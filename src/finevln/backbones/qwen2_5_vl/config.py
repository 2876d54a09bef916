"""Config of the Qwen2.5-VL backbones (``backbone.qwen``): where the weights are, how the
language model runs and trains, the prompt, and the text-action head.

The fields every backbone shares stay in ``backbone.vlm``: ``history_frames`` (T of
o_{t-T:t}, InternNav's ``num_history`` 8) and ``max_instruction_tokens``. The language
model's sizes come from the model directory's ``config.json``, not from ``backbone.vlm``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from finevln.core.config import Pattern, PosInt, Range


@dataclass(frozen=True)
class QwenVLConfig:
    # A local directory in the Hugging Face layout of Qwen2.5-VL-*-Instruct (or an InternVLA-N1
    # System-2 checkpoint saved that way): config.json, model.safetensors (or its index + shards),
    # tokenizer.json. Nothing is downloaded.
    model_dir: str = ""
    # Refuse a model directory of another size (0 = accept any): e.g. 3584 for Qwen2.5-VL-7B.
    expect_hidden_size: Annotated[int, Range(ge=0, hint="0 = accept any")] = 0
    # sdpa or eager honour FINE's 4-D additive mask; flash_attention_2 ignores custom masks and is
    # refused whenever the mask is not plain causal (always with FINE attached).
    attn_implementation: Literal["sdpa", "eager", "flash_attention_2"] = "sdpa"
    dtype: Literal["float32", "bfloat16"] = "float32"  # weights of the language model and merger ("bfloat16" on a GPU)
    gradient_checkpointing: bool = False
    # LoRA on the language model through peft (0 = off: the whole LM trains at train.lr_lm)
    lora_rank: Annotated[int, Range(ge=0, hint="0 = off")] = 0
    lora_alpha: float = 16.0
    lora_dropout: float = 0.0
    lora_targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
    prompt: Literal["navila", "internvla"] = "navila"  # the chat prompt around the frames and instruction (docs/qwen2_5_vl.md)
    # The processor's resize of a raw frame for the model's own vision encoder (InternNav: 384 px;
    # rounded to a multiple of patch_size * merge_size = 28, so 384 -> 392, a 28 x 28 patch grid).
    image_size: PosInt = 384
    max_pixels: PosInt = 313600  # refuse a frame larger than this after resizing (InternNav's max_pixels)
    # Text-action head (qwen2_5_vl_text): the longest answer in tokens, and what an unparsable
    # generated answer does ("forward", as NaVILA; or "stop"); every unparsable answer is counted.
    max_answer_tokens: PosInt = 16
    unparsable: Literal["forward", "stop"] = "forward"


@dataclass(frozen=True)
class QwenPrepareConfig:
    """``prepare.qwen``: the Qwen2.5-VL processor's settings when ``finevln prepare`` makes a store
    for the Qwen2.5-VL backbones (``prepare.processor=qwen2_5_vl``); the same names and meaning as
    in ``backbone.qwen``, whose values the training run must then repeat (the store records the
    tokenizer's and the vision encoder's identities, resize included, and training checks them)."""

    model_dir: str = ""  # the local Hugging Face directory whose tokenizer and frozen vision encoder make the store
    image_size: PosInt = 384  # frames resized to this, rounded to a multiple of 28 (384 -> 392 px: a 28 x 28 grid)
    max_pixels: PosInt = 313600  # refuse a resized frame larger than this
    # where the vision encoder runs (float32): "cpu", "cuda" or "cuda:N"
    device: Annotated[str, Pattern(r"cpu|cuda(:\d+)?", "cpu, cuda or cuda:N")] = "cpu"
