"""A tiny random-weight Qwen2.5-VL model directory, built offline, in the Hugging Face layout
the real loader reads (config.json, model.safetensors, tokenizer.json, preprocessor_config.json).

For tests and smoke runs only: the weights are random. The tokenizer is the MiniLM uncased
WordPiece vocabulary (shipped with the installed MiniLM) with Qwen's chat special tokens
appended after it, so its ids < 30522 are MiniLM's (the embedded data's instruction ids stay
valid) and the special tokens get ids 30522 and up.
"""

from __future__ import annotations

from pathlib import Path

QWEN_SPECIAL_TOKENS = ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                       "<|image_pad|>", "<|video_pad|>")


def build_tiny_tokenizer():
    """The MiniLM WordPiece tokenizer plus Qwen's special tokens (a ``PreTrainedTokenizerFast``)."""
    from finevln.encoders.text import load_tokenizer

    tok = load_tokenizer()
    tok.add_special_tokens({"additional_special_tokens": list(QWEN_SPECIAL_TOKENS)})
    tok.pad_token = "<|endoftext|>"
    tok.eos_token = "<|im_end|>"
    return tok


def write_tiny_model(path: str | Path, *, hidden_size: int = 32, num_layers: int = 2, num_heads: int = 4,
                     num_kv_heads: int = 2, intermediate_size: int = 64, vision_width: int = 16,
                     vision_depth: int = 1, vision_heads: int = 2, seed: int = 0) -> Path:
    """Write a random Qwen2.5-VL with the given sizes to ``path`` and return it. ``vision_width``
    is the width of f_enc (the vision blocks' output before the merger)."""
    import torch
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen2VLImageProcessorPil

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tok = build_tiny_tokenizer()
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    head_dim = hidden_size // num_heads
    # mrope sections split head_dim / 2 rotary frequencies into temporal / height / width
    half = head_dim // 2
    section = [half - 2 * (half // 4), half // 4, half // 4]
    cfg = Qwen2_5_VLConfig(
        text_config=dict(vocab_size=len(tok), hidden_size=hidden_size, intermediate_size=intermediate_size,
                         num_hidden_layers=num_layers, num_attention_heads=num_heads, num_key_value_heads=num_kv_heads,
                         max_position_embeddings=4096, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                                                        "mrope_section": section},
                         pad_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"], bos_token_id=None),
        vision_config=dict(depth=vision_depth, hidden_size=vision_width, intermediate_size=2 * vision_width,
                           num_heads=vision_heads, out_hidden_size=hidden_size, patch_size=14, spatial_merge_size=2,
                           temporal_patch_size=2, window_size=112, fullatt_block_indexes=[vision_depth - 1]),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )
    torch.manual_seed(seed)
    model = Qwen2_5_VLForConditionalGeneration(cfg)
    model.save_pretrained(str(path))
    tok.save_pretrained(str(path))
    Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=313600).save_pretrained(str(path))
    return path
