"""Loading a local Qwen2.5-VL directory (Hugging Face layout) and checking it: files, model type,
transformers' module layout, attention implementation. Nothing is downloaded."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from finevln.backbones.lm_adapter import check_attention  # noqa: F401  (re-exported: the Qwen backbones' check)
from finevln.backbones.weights import WEIGHT_FILES, read_tensors, state_identity, weight_files

SUPPORTED_LAYOUT = "model.visual + model.language_model + lm_head (transformers >= 4.52; tested with 5.27.1)"


def check_model_dir(model_dir: str | Path) -> Path:
    """The directory must exist and hold config.json, the weights and tokenizer.json; names the
    first missing file."""
    if not model_dir:
        raise ValueError("backbone.qwen.model_dir is empty: set it to a local Qwen2.5-VL directory "
                         "(Hugging Face layout; nothing is downloaded)")
    path = Path(model_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"backbone.qwen.model_dir={str(path)!r} is not a directory")
    for name in ("config.json", "tokenizer.json"):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path}: missing {name} (expected a Qwen2.5-VL model directory in the "
                                    "Hugging Face layout)")
    if not any((path / n).is_file() for n in WEIGHT_FILES):
        raise FileNotFoundError(f"{path}: missing model.safetensors (or model.safetensors.index.json and its shards)")
    raw = json.loads((path / "config.json").read_text())
    if raw.get("model_type") != "qwen2_5_vl":
        raise ValueError(f"{path}/config.json: model_type={raw.get('model_type')!r}, expected 'qwen2_5_vl'")
    return path


def check_layout(model: nn.Module) -> None:
    inner = getattr(model, "model", None)
    if not (hasattr(inner, "visual") and hasattr(inner, "language_model") and hasattr(model, "lm_head")):
        import transformers

        raise RuntimeError(f"transformers {transformers.__version__}: Qwen2_5_VLForConditionalGeneration does not "
                           f"have the module layout {SUPPORTED_LAYOUT}; install transformers >= 4.52")


def load_model(model_dir: str | Path, attn_implementation: str = "sdpa", dtype: str = "float32") -> nn.Module:
    from transformers import Qwen2_5_VLForConditionalGeneration

    path = check_model_dir(model_dir)
    if attn_implementation.startswith("flash") and importlib.util.find_spec("flash_attn") is None:
        raise ImportError("backbone.qwen.attn_implementation=flash_attention_2 needs the flash-attn package")
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        str(path), local_files_only=True, dtype=getattr(torch, dtype), attn_implementation=attn_implementation)
    check_layout(model)
    return model


def vision_config(model_dir: str | Path) -> Any:
    """The vision encoder's config (width ``hidden_size``, ``patch_size``, ``spatial_merge_size``)
    from the directory's config.json, without reading any weights."""
    from transformers import Qwen2_5_VLConfig

    path = check_model_dir(model_dir)
    return Qwen2_5_VLConfig.from_pretrained(str(path), local_files_only=True).vision_config


def read_vision_state(model_dir: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The vision encoder's weights (names without the ``model.visual.`` / ``visual.`` prefix)
    and their identity: the SHA-256 of f_enc's own tensors (name, dtype, shape, bytes; the
    merger is left out, it belongs to the backbone and trains), so two directories with the
    same frozen vision blocks give the same identity whatever their language model."""
    path = check_model_dir(model_dir)

    def visual(name: str) -> str | None:
        for prefix in ("model.visual.", "visual."):  # >= 4.52 names, then the 4.51 names
            if name.startswith(prefix):
                return name[len(prefix):]
        return None

    state = read_tensors(weight_files(path, lambda k: "visual." in k), visual)
    return state, state_identity({k: v for k, v in state.items() if not k.startswith("merger.")})


def load_vision_encoder(model_dir: str | Path, *, with_identity: bool = False) -> Any:
    """The frozen vision encoder f_enc (patch embedding + blocks; its merger belongs to the
    backbone), read from the model directory's weights only (no language model). With
    ``with_identity``: ``(encoder, identity)`` (``read_vision_state``)."""
    from transformers import Qwen2_5_VLConfig
    from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VisionTransformerPretrainedModel

    path = check_model_dir(model_dir)
    cfg = Qwen2_5_VLConfig.from_pretrained(str(path), local_files_only=True)
    vision = Qwen2_5_VisionTransformerPretrainedModel._from_config(cfg.vision_config)
    state, identity = read_vision_state(path)
    missing, _ = vision.load_state_dict(state, strict=False)
    if missing:
        raise RuntimeError(f"{path}: the vision encoder's weights are missing {missing[:3]}")
    vision = vision.float().eval().requires_grad_(False)
    return (vision, identity) if with_identity else vision
