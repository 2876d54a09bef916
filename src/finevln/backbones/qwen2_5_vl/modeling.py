"""Qwen2.5-VL backbones on transformers' own classes (``Qwen2_5_VLForConditionalGeneration``).

Transformers versions: the module layout handled is ``model.visual`` + ``model.language_model``
+ ``lm_head`` (transformers >= 4.52; tested with 5.27.1). The older layout (``visual`` +
``model`` = the text model, transformers 4.49-4.51, InternNav's pin 4.51) is refused with a
message; checkpoints saved by either release load, since transformers maps the old weight names.

Context (Lc tokens), as the model's chat template lays it out:
``<|im_start|>system ... user\\n`` + prompt intro + T history frames (``<|vision_start|>`` +
merged visual tokens + ``<|vision_end|>`` each; padded frames are padding tokens) + text +
current frame (V_t = merger(f_enc(o_t))) + text + instruction + text + ``<|im_end|>\\n<|im_start|>
assistant\\n`` + the head's tail: the n latent queries (DualVLN) or the teacher-forced answer
(text actions). Position ids are the model's own multimodal rotary index (3, B, Lc) from
``get_rope_index`` over these ids (padding excluded); FINE's S + 1 tokens continue as text
positions after the context (``base.extend_positions``). The LM runs on ``inputs_embeds`` with
the 4-D additive float mask under sdpa or eager attention.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from finevln.backbones.base import Context, extend_positions
from finevln.backbones.continuous.modeling import ContinuousPolicy
from finevln.backbones.lm_adapter import LMAdapter
from finevln.backbones.text_actions import TextActionHead, TextDecision, action_text, parse_action_text
from finevln.core.batch import NavBatch

if TYPE_CHECKING:
    from finevln.backbones.config import BackboneConfig

from finevln.backbones.qwen2_5_vl.loading import (SUPPORTED_LAYOUT, check_attention, check_layout, check_model_dir,
                                                  load_model, load_vision_encoder)

__all__ = ["QwenDualVLNPolicy", "QwenTextActionPolicy", "SUPPORTED_LAYOUT", "check_attention", "check_layout",
           "check_model_dir", "load_model", "load_vision_encoder", "parse_action_text", "action_text", "TextDecision"]


class _RopeIndex:
    """transformers' own ``get_rope_index`` without holding the whole ``Qwen2_5_VLModel``."""

    def __init__(self, config: Any) -> None:
        from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VLModel

        self.config = config
        self._fn = Qwen2_5_VLModel.get_rope_index
        self._vision_positions = Qwen2_5_VLModel.get_vision_position_ids

    def get_vision_position_ids(self, *args, **kwargs):
        return self._vision_positions(self, *args, **kwargs)

    def __call__(self, input_ids, mm_token_type_ids, image_grid_thw, attention_mask):
        return self._fn(self, input_ids, mm_token_type_ids, image_grid_thw=image_grid_thw,
                        attention_mask=attention_mask)[0]


class QwenVLBackbone(LMAdapter):
    """What both Qwen2.5-VL backbones share: loading, the context, the LM, positions, groups."""

    cfg: "BackboneConfig"

    def setup_qwen(self, cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]) -> None:
        q = cfg.qwen
        self.cfg, self.qcfg = cfg, q
        model = load_model(q.model_dir, q.attn_implementation, q.dtype)
        mcfg = model.config
        h = int(mcfg.text_config.hidden_size)
        if q.expect_hidden_size and h != q.expect_hidden_size:
            raise ValueError(f"{q.model_dir}: hidden size {h}, but backbone.qwen.expect_hidden_size="
                             f"{q.expect_hidden_size} (a model directory of another size)")
        if h % cfg.fine_readout_heads:
            raise ValueError(f"backbone.fine_readout_heads={cfg.fine_readout_heads} must divide the model's hidden size {h}")
        vcfg = mcfg.vision_config
        self.merge = int(vcfg.spatial_merge_size)
        if feature_dim != vcfg.hidden_size:
            raise ValueError(f"the frames' f_enc width is {feature_dim}, but {q.model_dir}'s vision encoder is "
                             f"{vcfg.hidden_size} wide (its merger reads the vision blocks' output)")
        if grid_hw[0] % self.merge or grid_hw[1] % self.merge:
            raise ValueError(f"the patch grid {tuple(grid_hw)} is not divisible by the spatial merge size {self.merge}")
        self.grid_hw = tuple(grid_hw)
        self.tokens_per_frame = grid_hw[0] * grid_hw[1] // self.merge ** 2
        self._hidden = h
        self.attn_implementation = q.attn_implementation
        self.lm = model.model.language_model
        self.merger = model.model.visual.merger
        self.lm_head = model.lm_head if self.uses_lm_head else None
        self._rope = _RopeIndex(mcfg)
        self.special = {"image": int(mcfg.image_token_id), "vs": int(mcfg.vision_start_token_id),
                        "ve": int(mcfg.vision_end_token_id)}
        self.vocab_size = int(mcfg.text_config.vocab_size)
        self.processor_ = type(self).processor(cfg)
        self.segments = self.processor_.prompt_segments()
        self.history_frames = cfg.vlm.history_frames
        del model  # the vision blocks live in the processor (f_enc, frozen), not in the policy
        if q.gradient_checkpointing:
            self.lm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if q.lora_rank:
            self.inject_lora(q)
        self.fine_readout = None

    uses_lm_head = False
    @classmethod
    def processor(cls, cfg: "BackboneConfig", **kwargs):
        from finevln.backbones.qwen2_5_vl.processor import QwenVLProcessor

        q = cfg.qwen
        return QwenVLProcessor(q.model_dir, cfg.vlm.max_instruction_tokens, prompt=q.prompt, image_size=q.image_size,
                               max_pixels=q.max_pixels, **kwargs)

    # --- context --------------------------------------------------------------------------------
    def visual_tokens(self, features: torch.Tensor) -> torch.Tensor:
        """(N, Np, Df) row-major f_enc -> (N, Np / m^2, H) merged tokens (the model's merger)."""
        n, np_, d = features.shape
        gh, gw = self.grid_hw
        m = self.merge
        x = features.reshape(n, gh // m, m, gw // m, m, d).permute(0, 1, 3, 2, 4, 5).reshape(-1, d)
        dtype = self.merger.ln_q.weight.dtype
        return self.merger(x.to(dtype)).view(n, np_ // m ** 2, -1).float()

    def tail(self, batch: NavBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
        """The head's tokens after the prompt: (embeddings (B, Q, H), ids (B, Q), valid (B, Q),
        FINE must not read them)."""
        raise NotImplementedError

    def encode_context(self, batch: NavBatch) -> Context:
        self.check_batch(batch)
        b = batch.batch_size
        device = batch.current_features.device
        n = self.tokens_per_frame
        ids_parts: list[torch.Tensor] = []
        emb_parts: list[torch.Tensor] = []
        valid_parts: list[torch.Tensor] = []
        type_parts: list[torch.Tensor] = []

        def text(ids: list[int] | torch.Tensor, valid: torch.Tensor | None = None) -> None:
            t = torch.as_tensor(ids, dtype=torch.long, device=device)
            t = t.unsqueeze(0).expand(b, -1) if t.ndim == 1 else t
            ids_parts.append(t)
            emb_parts.append(self.embed(t))
            valid_parts.append(torch.ones_like(t, dtype=torch.bool) if valid is None else valid.bool())
            type_parts.append(torch.zeros_like(t, dtype=torch.int32))

        def image(tokens: torch.Tensor, valid: torch.Tensor) -> None:  # tokens (B, n, H), valid (B,)
            vs = torch.full((b, 1), self.special["vs"], dtype=torch.long, device=device)
            ve = torch.full((b, 1), self.special["ve"], dtype=torch.long, device=device)
            img = torch.full((b, n), self.special["image"], dtype=torch.long, device=device)
            ids_parts.append(torch.cat([vs, img, ve], 1))
            emb_parts.append(torch.cat([self.embed(vs), tokens, self.embed(ve)], 1))
            valid_parts.append(valid[:, None].expand(b, n + 2))
            type_parts.append(torch.cat([torch.zeros_like(vs), torch.ones_like(img), torch.zeros_like(ve)], 1).int())

        v_t = self.lay_out_prompt(batch, text, image)
        prompt_len = sum(p.shape[1] for p in ids_parts)
        tail_emb, tail_ids, tail_valid, blind = self.tail(batch)
        ids_parts.append(tail_ids)
        emb_parts.append(tail_emb)
        valid_parts.append(tail_valid)
        type_parts.append(torch.zeros_like(tail_ids, dtype=torch.int32))
        ids = torch.cat(ids_parts, 1)
        valid = torch.cat(valid_parts, 1)
        mm = torch.cat(type_parts, 1)
        frames = valid[:, :, None] & (mm == 1)[:, :, None]
        images_per_sample = (frames.squeeze(-1).sum(1) // n).tolist()
        grid = torch.tensor([[1, *self.grid_hw]] * int(sum(images_per_sample)), dtype=torch.long, device=device)
        position_ids = self._rope(ids, mm, grid, valid.long())  # (3, B, Lc), the model's own index
        return self.make_context(torch.cat(emb_parts, 1), valid, position_ids, v_t, batch, prompt_len,
                                 tail_ids.shape[1], blind)

    def query_index(self, prompt_len: int, q: int, device) -> torch.Tensor:
        return torch.arange(prompt_len, prompt_len + q, device=device)

    def extend_positions(self, position_ids: torch.Tensor, extra: int) -> torch.Tensor:
        return extend_positions(position_ids, extra)  # (3, B, L): FINE's tokens are text positions

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """"vision": the merger (the vision blocks are f_enc, frozen, in the processor); "lm":
        everything else that trains (the LM, or only its LoRA adapters, and the head)."""
        vision = [p for p in self.merger.parameters() if p.requires_grad]
        ids = {id(p) for p in vision}
        return {"lm": [p for p in self.parameters() if p.requires_grad and id(p) not in ids], "vision": vision}



class QwenDualVLNPolicy(QwenVLBackbone, ContinuousPolicy):
    """InternVLA-N1's DualVLN on Qwen2.5-VL: n learned latent queries after the prompt (the
    ``<traj>`` tokens), their last hidden states through the latent MLP into the flow-matching
    trajectory head (System 1, ``FlowTrajectoryHead``); loss, sampling and the waypoint
    controller are ``ContinuousPolicy``'s."""

    kind = "continuous"

    def __init__(self, cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]) -> None:
        nn.Module.__init__(self)
        self.setup_qwen(cfg, feature_dim, grid_hw)
        h = self.hidden_size
        # initialised like the model's own embeddings (scale of embed_tokens)
        std = float(self.lm.embed_tokens.weight.detach().float().std())
        self.latent_queries = nn.Parameter(torch.randn(cfg.continuous.num_queries, h) * std)
        self.build_system1(cfg, h)

    def tail(self, batch: NavBatch):
        b = batch.batch_size
        q = self.latent_queries.shape[0]
        device = self.latent_queries.device
        ids = torch.full((b, q), self.special["vs"], dtype=torch.long, device=device)  # placeholder ids (text type)
        return (self.latent_queries.float().unsqueeze(0).expand(b, -1, -1), ids,
                torch.ones(b, q, dtype=torch.bool, device=device), False)


# --- NaVILA-style text actions (the head and parser: finevln.backbones.text_actions) -------------
class QwenTextActionPolicy(TextActionHead, QwenVLBackbone):
    """NaVILA's text actions on Qwen2.5-VL: the model writes "The next action is ..."; trained
    with cross-entropy on the answer tokens (teacher forcing; FINE's tokens do not read the
    answer), decoded greedily at inference and parsed into primitive actions
    (``TextActionHead``). An answer ends with ``<|im_end|>``."""

    def __init__(self, cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]) -> None:
        nn.Module.__init__(self)
        self.setup_qwen(cfg, feature_dim, grid_hw)
        q = cfg.qwen
        self.setup_text_actions(q.max_answer_tokens, q.unparsable, ["<|im_end|>"], "backbone.qwen")
