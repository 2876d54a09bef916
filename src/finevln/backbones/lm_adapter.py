"""What the backbones on a transformers language model share (Qwen2.5-VL's, NaVILA's Llama): the
LM run on ``inputs_embeds`` under the 4-D additive float mask, the head's query states, the batch
checks, LoRA through peft, and the FINE readout.

A subclass sets ``cfg``, ``lm`` (the decoder stack: ``embed_tokens``, ``norm``, called with
``inputs_embeds=``), ``attn_implementation``, ``grid_hw``, ``history_frames``, ``vocab_size``,
``_hidden`` and ``fine_readout`` (None until ``attach_fine``).
"""

from __future__ import annotations

import importlib.util
from typing import Any

import torch
from torch import nn

from finevln.backbones.base import Context, causal_context_mask
from finevln.backbones.small_vlm.vlm import FineReadout
from finevln.core.batch import NavBatch


def check_attention(impl: str, custom_mask: bool, field: str = "backbone.qwen") -> None:
    if impl.startswith("flash") and custom_mask:
        raise ValueError(f"{field}.attn_implementation={impl!r} ignores custom attention masks, but FINE's "
                         "token-isolation mask (and padded history frames) need one: use sdpa or eager")


class LMAdapter(nn.Module):
    """The shared part of the transformers-LM backbones (module docstring)."""

    config_field = "backbone.qwen"  # the config section messages name

    def inject_lora(self, section: Any) -> None:
        """LoRA adapters (``section.lora_rank`` / ``lora_alpha`` / ``lora_dropout`` / ``lora_targets``)
        in the LM; everything else in it is frozen."""
        if importlib.util.find_spec("peft") is None:
            raise ImportError(f"{self.config_field}.lora_rank > 0 needs peft (pip install 'finevln[lora]')")
        from peft import LoraConfig, inject_adapter_in_model

        config = LoraConfig(r=section.lora_rank, lora_alpha=section.lora_alpha, lora_dropout=section.lora_dropout,
                            target_modules=list(section.lora_targets))
        self.lm.requires_grad_(False)
        inject_adapter_in_model(config, self.lm)
        for name, p in self.lm.named_parameters():
            p.requires_grad_("lora_" in name)

    @property
    def hidden_size(self) -> int:
        return self._hidden

    @property
    def lm_dtype(self) -> torch.dtype:
        return self.lm.norm.weight.dtype

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.lm.embed_tokens(ids).float()

    def check_batch(self, batch: NavBatch) -> None:
        b = batch.batch_size
        np_ = self.grid_hw[0] * self.grid_hw[1]
        if batch.current_features.shape[1] != np_:
            raise ValueError(f"batch.current_features has {batch.current_features.shape[1]} patches, expected "
                             f"{np_} (grid {self.grid_hw})")
        if self.history_frames and tuple(batch.history_features.shape[:3]) != (b, self.history_frames, np_):
            raise ValueError(f"batch.history_features has shape {tuple(batch.history_features.shape)}, expected "
                             f"({b}, {self.history_frames}, {np_}, Df) (backbone.vlm.history_frames)")
        if int(batch.instruction_ids.max()) >= self.vocab_size or int(batch.instruction_ids.min()) < 0:
            raise ValueError(f"batch.instruction_ids outside [0, {self.vocab_size}) (the model's vocabulary)")

    def lay_out_prompt(self, batch: NavBatch, text: Any, image: Any) -> torch.Tensor:
        """The prompt in order, through the backbone's ``text(ids, valid=None)`` and ``image(tokens
        (B, n, H), valid (B,))``: ``segments["intro"]``; the T history frames (each followed by
        ``segments["between"]`` but the last, where the segments have it); ``before_current``; the
        current frame; ``before_task``; the instruction; ``after_task``. Returns V_t (B, n, H)."""
        seg = self.segments
        b = batch.batch_size
        text(seg["intro"])
        th = self.history_frames
        if th:
            hist = self.visual_tokens(batch.history_features.flatten(0, 1)).view(b, th, self.tokens_per_frame, -1)
            for k in range(th):
                image(hist[:, k], batch.history_mask[:, k])
                if k < th - 1 and "between" in seg:
                    text(seg["between"])
        text(seg["before_current"])
        v_t = self.visual_tokens(batch.current_features)  # V_t (B, n, H)
        image(v_t, torch.ones(b, dtype=torch.bool, device=batch.current_features.device))
        text(seg["before_task"])
        text(batch.instruction_ids, batch.instruction_mask)
        text(seg["after_task"])
        return v_t

    def make_context(self, inputs_embeds: torch.Tensor, valid: torch.Tensor, position_ids: torch.Tensor,
                     visual_tokens: torch.Tensor, batch: NavBatch, prompt_len: int, tail_len: int,
                     blind: bool) -> Context:
        """The ``Context`` of an assembled sequence [prompt (``prompt_len`` tokens); the head's tail
        (``tail_len``)]: the causal mask with padding, the query index, the tail FINE must not read
        (``blind``); under ``torch.no_grad()`` it is kept for generation (``_last_context``)."""
        b, lc = valid.shape
        fine_blind = None
        if blind:
            fine_blind = torch.zeros(b, lc, dtype=torch.bool, device=valid.device)
            fine_blind[:, prompt_len:] = True
        ctx = Context(inputs_embeds=inputs_embeds, mask4d=causal_context_mask(valid), position_ids=position_ids,
                      valid=valid, visual_tokens=visual_tokens, patch_features=batch.current_features,
                      query_index=self.query_index(prompt_len, tail_len, valid.device), fine_blind=fine_blind)
        if not torch.is_grad_enabled():
            self._last_context = (ctx, prompt_len)  # for generation in act (inference only)
        return ctx

    def run_lm(self, inputs_embeds: torch.Tensor, mask4d: torch.Tensor,
               position_ids: torch.Tensor | None = None) -> torch.Tensor:
        if self.attn_implementation.startswith("flash"):
            length = mask4d.shape[-1]
            causal = torch.ones(length, length, dtype=torch.bool, device=mask4d.device).tril()
            check_attention(self.attn_implementation, not torch.equal(mask4d[:, 0] == 0, causal.expand_as(mask4d[:, 0])),
                            self.config_field)
        dtype = self.lm_dtype
        device_type = inputs_embeds.device.type
        if torch.is_autocast_enabled(device_type):
            dtype = torch.get_autocast_dtype(device_type)
        mask4d = mask4d.clamp(min=torch.finfo(dtype).min).to(dtype)
        out = self.lm(inputs_embeds=inputs_embeds.to(self.lm_dtype), attention_mask=mask4d, position_ids=position_ids,
                      use_cache=False)
        return out.last_hidden_state.float()

    @staticmethod
    def query_states(hidden: torch.Tensor, ctx: Context) -> torch.Tensor:
        return hidden.index_select(1, ctx.query_index)

    def attach_fine(self, num_tokens: int) -> None:
        if num_tokens > 0:
            check_attention(self.attn_implementation, True, self.config_field)
        if num_tokens > 0 and self.fine_readout is None:
            device = self.lm.norm.weight.device
            self.fine_readout = FineReadout(self.hidden_size, self.cfg.fine_readout_heads).to(device)
