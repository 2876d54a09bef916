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

import importlib.util
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from finevln.backbones.base import Context, causal_context_mask, extend_positions
from finevln.backbones.continuous.modeling import ContinuousPolicy
from finevln.backbones.small_vlm.vlm import FineReadout, condition_on_fine
from finevln.core.actions import FORWARD_STEP_M, NUM_ACTIONS, TURN_STEP_DEG, Action
from finevln.core.batch import NavBatch

if TYPE_CHECKING:
    from finevln.backbones.config import BackboneConfig

from finevln.backbones.qwen2_5_vl.loading import (SUPPORTED_LAYOUT, check_attention, check_layout, check_model_dir,
                                                  load_model, load_vision_encoder)

__all__ = ["QwenDualVLNPolicy", "QwenTextActionPolicy", "SUPPORTED_LAYOUT", "check_attention", "check_layout",
           "check_model_dir", "load_model", "load_vision_encoder", "parse_action_text", "action_text"]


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


class QwenVLBackbone(nn.Module):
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
            self._inject_lora(q)
        self.fine_readout = None

    uses_lm_head = False

    def _inject_lora(self, q) -> None:
        if importlib.util.find_spec("peft") is None:
            raise ImportError("backbone.qwen.lora_rank > 0 needs peft (pip install peft)")
        from peft import LoraConfig, inject_adapter_in_model

        config = LoraConfig(r=q.lora_rank, lora_alpha=q.lora_alpha, lora_dropout=q.lora_dropout,
                            target_modules=list(q.lora_targets))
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

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return self.lm.embed_tokens(ids).float()

    def tail(self, batch: NavBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
        """The head's tokens after the prompt: (embeddings (B, Q, H), ids (B, Q), valid (B, Q),
        FINE must not read them)."""
        raise NotImplementedError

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

    def encode_context(self, batch: NavBatch) -> Context:
        self.check_batch(batch)
        b = batch.batch_size
        device = batch.current_features.device
        n = self.tokens_per_frame
        seg = self.segments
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

        text(seg["intro"])
        th = self.history_frames
        if th:
            hist = self.visual_tokens(batch.history_features.flatten(0, 1)).view(b, th, n, -1)
            for k in range(th):
                image(hist[:, k], batch.history_mask[:, k])
        text(seg["before_current"])
        v_t = self.visual_tokens(batch.current_features)  # V_t (B, n, H)
        image(v_t, torch.ones(b, dtype=torch.bool, device=device))
        text(seg["before_task"])
        text(batch.instruction_ids, batch.instruction_mask)
        text(seg["after_task"])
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
        lc = ids.shape[1]
        q = tail_ids.shape[1]
        fine_blind = None
        if blind:
            fine_blind = torch.zeros(b, lc, dtype=torch.bool, device=device)
            fine_blind[:, prompt_len:] = True
        ctx = Context(inputs_embeds=torch.cat(emb_parts, 1), mask4d=causal_context_mask(valid), position_ids=position_ids,
                      valid=valid, visual_tokens=v_t, patch_features=batch.current_features,
                      query_index=self.query_index(prompt_len, q, device), fine_blind=fine_blind)
        if not torch.is_grad_enabled():
            self._last_context = (ctx, prompt_len)  # for generation in act (inference only)
        return ctx

    def query_index(self, prompt_len: int, q: int, device) -> torch.Tensor:
        return torch.arange(prompt_len, prompt_len + q, device=device)

    def run_lm(self, inputs_embeds: torch.Tensor, mask4d: torch.Tensor,
               position_ids: torch.Tensor | None = None) -> torch.Tensor:
        if self.attn_implementation.startswith("flash"):
            length = mask4d.shape[-1]
            causal = torch.ones(length, length, dtype=torch.bool, device=mask4d.device).tril()
            check_attention(self.attn_implementation, not torch.equal(mask4d[:, 0] == 0, causal.expand_as(mask4d[:, 0])))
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

    def extend_positions(self, position_ids: torch.Tensor, extra: int) -> torch.Tensor:
        return extend_positions(position_ids, extra)  # (3, B, L): FINE's tokens are text positions

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """"vision": the merger (the vision blocks are f_enc, frozen, in the processor); "lm":
        everything else that trains (the LM, or only its LoRA adapters, and the head)."""
        vision = [p for p in self.merger.parameters() if p.requires_grad]
        ids = {id(p) for p in vision}
        return {"lm": [p for p in self.parameters() if p.requires_grad and id(p) not in ids], "vision": vision}

    def attach_fine(self, num_tokens: int) -> None:
        if num_tokens > 0:
            check_attention(self.attn_implementation, True)
        if num_tokens > 0 and self.fine_readout is None:
            device = self.lm.norm.weight.device
            self.fine_readout = FineReadout(self.hidden_size, self.cfg.fine_readout_heads).to(device)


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


# --- NaVILA-style text actions --------------------------------------------------------------------
FORWARD_CM = (25, 50, 75)
TURN_DEG = (15, 30, 45)
_ACTION_RE = re.compile(r"\b(stop)\b|forward\s+(\d+(?:\.\d+)?)\s*(cm|centimet\w*|m\b|met\w*)?|"
                        r"turn\s+(left|right)\s+(?:by\s+)?(\d+(?:\.\d+)?)", re.IGNORECASE)


def _snap(value: float, allowed: tuple[int, ...]) -> int:
    return min(allowed, key=lambda a: (abs(a - value), a))


def parse_action_text(text: str) -> list[int] | None:
    """"The next action is move forward 75 cm" -> [FORWARD] * 3; "turn left 30 degrees" ->
    [LEFT] * 2; "stop" -> [STOP]. Distances snap to 25 / 50 / 75 cm, angles to 15 / 30 / 45
    degrees; the first action phrase counts. None when no action phrase is found."""
    m = _ACTION_RE.search(text)
    if m is None:
        return None
    if m.group(1):
        return [int(Action.STOP)]
    if m.group(2) is not None:
        value = float(m.group(2))
        unit = (m.group(3) or "cm").lower()
        if unit == "m" or unit.startswith("met"):
            value *= 100.0
        return [int(Action.MOVE_FORWARD)] * (_snap(value, FORWARD_CM) // round(FORWARD_STEP_M * 100))
    turn = Action.TURN_LEFT if m.group(4).lower() == "left" else Action.TURN_RIGHT
    return [int(turn)] * (_snap(float(m.group(5)), TURN_DEG) // round(TURN_STEP_DEG))


def action_text(actions: list[int]) -> str:
    """The answer for the next primitives (the run of the first action, at most 3): the
    inverse of ``parse_action_text``."""
    first = int(actions[0])
    k = 1
    while k < min(3, len(actions)) and int(actions[k]) == first:
        k += 1
    if first == Action.STOP:
        return "The next action is stop."
    if first == Action.MOVE_FORWARD:
        return f"The next action is move forward {k * round(FORWARD_STEP_M * 100)} cm."
    side = "left" if first == Action.TURN_LEFT else "right"
    return f"The next action is turn {side} {k * round(TURN_STEP_DEG)} degrees."


@dataclass
class TextDecision:
    text: str
    primitives: list[int]  # the expanded primitive actions (Action ids)
    parsed: bool  # False: the answer was unparsable and ``primitives`` is the fallback


class QwenTextActionPolicy(QwenVLBackbone):
    """NaVILA's text actions on Qwen2.5-VL: the model writes "The next action is ..."; trained
    with cross-entropy on the answer tokens (teacher forcing; FINE's tokens do not read the
    answer), decoded greedily at inference and parsed into primitive actions. The head reads
    FINE through the readout on the answer positions' hidden states before ``lm_head``."""

    kind = "discrete"
    uses_lm_head = True
    CHUNK = 3  # the answer covers the run of the first action over the next 3 expert actions

    def __init__(self, cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]) -> None:
        nn.Module.__init__(self)
        self.setup_qwen(cfg, feature_dim, grid_hw)
        self.max_answer = cfg.qwen.max_answer_tokens
        self.eos_id = int(self.processor_.tokenizer.convert_tokens_to_ids("<|im_end|>"))
        # every answer the expert can give, tokenised once: (K, A) ids, -100 padded
        answers: dict[str, list[int]] = {}
        for a in range(NUM_ACTIONS):
            for k in (1, 2, 3):
                t = action_text([a] * k)
                answers[t] = self.processor_.text_ids(t) + [self.eos_id]
        longest = max(len(v) for v in answers.values())
        if longest > self.max_answer:
            raise ValueError(f"answers need {longest} tokens, more than backbone.qwen.max_answer_tokens={self.max_answer}")
        self.answer_len = longest
        self._answers = {t: ids + [-100] * (longest - len(ids)) for t, ids in answers.items()}
        self.unparsable_count = 0

    def answer_labels(self, batch: NavBatch) -> torch.Tensor:
        chunk = batch.action_chunk
        rows = []
        for i in range(batch.batch_size):
            acts = [int(batch.action[i])] + [int(a) for a in chunk[i, 1:self.CHUNK].tolist() if a >= 0]
            rows.append(self._answers[action_text(acts)])
        return torch.tensor(rows, dtype=torch.long, device=batch.action.device)

    def tail(self, batch: NavBatch):
        labels = self.answer_labels(batch)
        valid = labels >= 0
        ids = labels.clamp(min=0)
        return self.embed(ids), ids, valid, True

    def query_index(self, prompt_len: int, q: int, device) -> torch.Tensor:
        return torch.arange(prompt_len - 1, prompt_len - 1 + q, device=device)  # the states predicting the answer

    def fit_to_data(self, dataset: Any) -> None:
        return None

    def logits(self, h_t: torch.Tensor, fine_tokens: torch.Tensor | None) -> torch.Tensor:
        h = condition_on_fine(self.fine_readout, h_t, fine_tokens)
        return self.lm_head(h.to(self.lm_head.weight.dtype)).float()

    def action_loss(self, h_t, fine_tokens, batch):
        """Cross-entropy on the answer tokens, per sample over its tokens, then over the batch."""
        labels = self.answer_labels(batch)
        logits = self.logits(h_t, fine_tokens)
        valid = labels >= 0
        ce = nn.functional.cross_entropy(logits.flatten(0, 1), labels.clamp(min=0).flatten(), reduction="none")
        ce = ce.view_as(labels) * valid
        loss = (ce.sum(1) / valid.sum(1).clamp(min=1)).mean()
        correct = ((logits.argmax(-1) == labels) | ~valid).all(1).float().mean()
        return loss, {"answer_ce": loss.detach(), "answer_exact": correct.detach()}

    @torch.no_grad()
    def generate(self, fine_tokens: torch.Tensor | None) -> list[str]:
        """Greedy decoding after the prompt of the last encoded context; FINE's processed tokens
        (computed over the prompt) condition every step through the readout."""
        ctx, p = self._last_context
        seq = ctx.inputs_embeds[:, :p]
        valid = ctx.valid[:, :p]
        pos = ctx.position_ids[..., :p]
        b = seq.shape[0]
        out = torch.zeros(b, 0, dtype=torch.long, device=seq.device)
        done = torch.zeros(b, dtype=torch.bool, device=seq.device)
        for _ in range(self.max_answer):
            hidden = self.run_lm(seq, causal_context_mask(valid), pos)
            token = self.logits(hidden[:, -1:], fine_tokens)[:, 0].argmax(-1)
            token = torch.where(done, torch.full_like(token, self.eos_id), token)
            out = torch.cat([out, token[:, None]], 1)
            done |= token == self.eos_id
            if bool(done.all()):
                break
            seq = torch.cat([seq, self.embed(token[:, None])], 1)
            valid = torch.cat([valid, torch.ones(b, 1, dtype=torch.bool, device=seq.device)], 1)
            pos = extend_positions(pos, 1)
        tok = self.processor_.tokenizer
        return [tok.decode([t for t in row if t != self.eos_id], skip_special_tokens=True) for row in out.tolist()]

    @torch.no_grad()
    def act(self, h_t, fine_tokens):
        """One ``TextDecision`` per sample. An unparsable answer is counted
        (``unparsable_count``) and falls back to ``backbone.qwen.unparsable``: one forward step
        (NaVILA's fallback) or stop."""
        decisions = []
        for text in self.generate(fine_tokens):
            prims = parse_action_text(text)
            if prims is None:
                self.unparsable_count += 1
                fallback = Action.MOVE_FORWARD if self.qcfg.unparsable == "forward" else Action.STOP
                decisions.append(TextDecision(text, [int(fallback)], False))
            else:
                decisions.append(TextDecision(text, prims, True))
        return decisions

    @classmethod
    def action_chunk(cls, cfg: "BackboneConfig") -> int:
        return cls.CHUNK

    def to_command(self, decision: list[TextDecision]) -> int:
        """The first primitive of the first sample's answer, for ``NavEnv.step``; the agent
        re-plans at every step (receding horizon, like the discrete head's chunks)."""
        action = int(decision[0].primitives[0])
        if not 0 <= action < NUM_ACTIONS:
            raise RuntimeError(f"policy produced action id {action}")
        return action
