"""Config of the NaVILA backbone (``backbone.navila``): where the VILA checkpoint is, how the
language model runs and trains, how much of the vision tower trains, and the text-action head.

The fields every backbone shares stay in ``backbone.vlm``: ``history_frames`` (NaVILA: 7 history
frames + the current one = its 8 video frames) and ``max_instruction_tokens``. The sizes come
from the checkpoint's sub-folder configs (``llm/``, ``vision_tower/``, ``mm_projector/``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from finevln.core.config import NonNegInt, Pattern, PosInt, Range


@dataclass(frozen=True)
class NavilaConfig:
    # A local NaVILA / VILA checkpoint folder as VILA's ``save_pretrained`` writes it: config.json
    # (model_type llava_llama) and the sub-model folders llm/ (LlamaForCausalLM + tokenizer),
    # vision_tower/ (SiglipVisionModel + its image processor) and mm_projector/ (mlp_downsample).
    # Nothing is downloaded.
    model_dir: str = ""
    # Refuse a checkpoint of another size (0 = accept any): 4096 for NaVILA's Llama-3-8B.
    expect_hidden_size: Annotated[int, Range(ge=0, hint="0 = accept any")] = 0
    # sdpa or eager honour FINE's 4-D additive mask; flash_attention_2 ignores custom masks and is
    # refused whenever the mask is not plain causal (always with FINE attached).
    attn_implementation: Literal["sdpa", "eager", "flash_attention_2"] = "sdpa"
    dtype: Literal["float32", "bfloat16"] = "float32"  # weights of the LM, projector and tuned vision layers ("bfloat16" on a GPU)
    gradient_checkpointing: bool = False
    # The last k of the vision tower's layers up to mm_vision_select_layer train with the policy
    # (the "vision" group, train.lr_vision); the layers before them are f_enc, frozen, run once per
    # frame by the processor. NaVILA tunes its whole tower; training here reads stored f_enc
    # features, so only the top k layers can train (0 = the whole tower is f_enc, frozen).
    tuned_vision_layers: NonNegInt = 0
    # LoRA on the language model through peft (0 = off: the whole LM trains at train.lr_lm)
    lora_rank: Annotated[int, Range(ge=0, hint="0 = off")] = 0
    lora_alpha: float = 16.0
    lora_dropout: float = 0.0
    lora_targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
    # Text-action head: the longest answer in tokens, and what an unparsable generated answer does
    # ("forward", as NaVILA; or "stop"); every unparsable answer is counted.
    max_answer_tokens: PosInt = 16
    unparsable: Literal["forward", "stop"] = "forward"


@dataclass(frozen=True)
class NavilaPrepareConfig:
    """``prepare.navila``: the NaVILA processor's settings when ``finevln prepare`` makes a store for
    the NaVILA backbone (``prepare.processor=navila``); the same names and meaning as in
    ``backbone.navila``, whose values the training run must then repeat (the store records the
    tokenizer's and f_enc's identities, and training checks them)."""

    model_dir: str = ""  # the local VILA checkpoint folder whose tokenizer and frozen vision tower make the store
    tuned_vision_layers: NonNegInt = 0  # f_enc stops this many layers below mm_vision_select_layer
    # where the vision tower runs (float32): "cpu", "cuda" or "cuda:N"
    device: Annotated[str, Pattern(r"cpu|cuda(:\d+)?", "cpu, cuda or cuda:N")] = "cpu"
