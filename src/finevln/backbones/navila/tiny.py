"""A tiny random-weight NaVILA / VILA checkpoint folder, built offline, in the layout VILA's
``save_pretrained`` writes and ``finevln.backbones.navila.loading`` reads: config.json
(llava_llama), llm/ (LlamaForCausalLM + tokenizer), vision_tower/ (SiglipVisionModel + its image
processor), mm_projector/ (mlp_downsample: config.json + model.safetensors named layers.*).

For tests and smoke runs only: the weights are random. The tokenizer is the MiniLM uncased
WordPiece vocabulary with Llama-3's special tokens appended (ids < 30522 are MiniLM's, so the
embedded data's instruction ids stay valid) and, as Llama-3's, a post-processor that puts
``<|begin_of_text|>`` before every encoded text.
"""

from __future__ import annotations

import json
from pathlib import Path

LLAMA3_SPECIAL_TOKENS = ("<|begin_of_text|>", "<|end_of_text|>", "<|start_header_id|>", "<|end_header_id|>",
                         "<|eot_id|>")


def build_tiny_tokenizer():
    """MiniLM's WordPiece + Llama-3's special tokens, BOS prepended (a ``PreTrainedTokenizerFast``)."""
    import copy

    from tokenizers.processors import TemplateProcessing
    from transformers import PreTrainedTokenizerFast

    from finevln.encoders.text import load_tokenizer

    backend = copy.deepcopy(load_tokenizer().backend_tokenizer)
    tok = PreTrainedTokenizerFast(tokenizer_object=backend)
    tok.add_special_tokens({"additional_special_tokens": list(LLAMA3_SPECIAL_TOKENS)})
    bos = tok.convert_tokens_to_ids("<|begin_of_text|>")
    tok.backend_tokenizer.post_processor = TemplateProcessing(single="<|begin_of_text|> $A",
                                                              pair="<|begin_of_text|> $A $B",
                                                              special_tokens=[("<|begin_of_text|>", bos)])
    tok.bos_token, tok.eos_token, tok.pad_token = "<|begin_of_text|>", "<|end_of_text|>", "<|end_of_text|>"
    return tok


def write_tiny_checkpoint(path: str | Path, *, hidden_size: int = 32, num_layers: int = 2, num_heads: int = 4,
                          num_kv_heads: int = 2, intermediate_size: int = 64, vision_width: int = 16,
                          vision_layers: int = 2, vision_heads: int = 2, image_size: int = 56, patch_size: int = 14,
                          select_layer: int = -2, seed: int = 0) -> Path:
    """Write a random NaVILA-layout checkpoint with the given sizes to ``path`` and return it.
    ``vision_width`` is f_enc's width; the patch grid is ``image_size / patch_size`` each way."""
    import torch
    from safetensors.torch import save_file
    from transformers import (LlamaConfig, LlamaForCausalLM, SiglipImageProcessorPil, SiglipVisionConfig,
                              SiglipVisionModel)

    from finevln.backbones.navila.projector import MlpDownsampleProjector

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tok = build_tiny_tokenizer()
    torch.manual_seed(seed)
    llm_cfg = LlamaConfig(vocab_size=len(tok), hidden_size=hidden_size, intermediate_size=intermediate_size,
                          num_hidden_layers=num_layers, num_attention_heads=num_heads, num_key_value_heads=num_kv_heads,
                          max_position_embeddings=4096, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id,
                          tie_word_embeddings=False)
    LlamaForCausalLM(llm_cfg).save_pretrained(str(path / "llm"))
    tok.save_pretrained(str(path / "llm"))
    vision_cfg = SiglipVisionConfig(hidden_size=vision_width, intermediate_size=2 * vision_width,
                                    num_hidden_layers=vision_layers, num_attention_heads=vision_heads,
                                    image_size=image_size, patch_size=patch_size)
    # the weight names VILA's checkpoints have (transformers 4: ``vision_model.`` before each name)
    vision = SiglipVisionModel(vision_cfg)
    vision.save_pretrained(str(path / "vision_tower"))
    body = {k[len("vision_model."):] if k.startswith("vision_model.") else k: v for k, v in vision.state_dict().items()}
    save_file({f"vision_model.{k}": v.contiguous() for k, v in body.items()},
              str(path / "vision_tower" / "model.safetensors"), metadata={"format": "pt"})
    SiglipImageProcessorPil(size={"height": image_size, "width": image_size}).save_pretrained(str(path / "vision_tower"))
    (path / "mm_projector").mkdir(exist_ok=True)
    projector = MlpDownsampleProjector(vision_width, hidden_size)
    save_file({k: v.contiguous() for k, v in projector.state_dict().items()}, str(path / "mm_projector" / "model.safetensors"),
              metadata={"format": "pt"})
    projector_cfg = {"model_type": "v2l_projector", "mm_projector_type": "mlp_downsample",
                     "architectures": ["MultimodalProjector"]}
    (path / "mm_projector" / "config.json").write_text(json.dumps(projector_cfg, indent=2))
    top = {"model_type": "llava_llama", "architectures": ["LlavaLlamaModel"], "hidden_size": hidden_size,
           "mm_hidden_size": vision_width, "mm_vision_select_layer": select_layer,
           "mm_vision_select_feature": "cls_patch", "mm_projector_type": "mlp_downsample",
           "image_aspect_ratio": "resize", "num_video_frames": 8, "model_dtype": "torch.float32",
           "llm_cfg": json.loads(llm_cfg.to_json_string()), "vision_tower_cfg": json.loads(vision_cfg.to_json_string()),
           "mm_projector_cfg": projector_cfg}
    (path / "config.json").write_text(json.dumps(top, indent=2))
    return path
