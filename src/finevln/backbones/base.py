"""The ``Backbone`` protocol: what a VLN policy offers so that FINE can attach to it.

Eq. (fine_forward): h_t, E~exp_t, e~imp_t = pi_theta(I, o_{t-T:t}, E^exp_t, e^imp_t), and
Eq. (fine_action): a_t ~ D_theta(. | h_t, E~exp_t, e~imp_t). A backbone therefore splits into

1. ``encode_context(batch) -> Context``: the multimodal context as input embeddings with its
   4-D additive mask, plus what FINE reads (V_t, the projected current visual tokens, and
   X_t = f_enc(o_t), the frozen patch features);
2. ``run_lm(inputs_embeds, mask4d, position_ids) -> hidden``: the language model over any
   sequence (the context alone, or the context followed by FINE's S + 1 tokens under the
   token-isolation mask); a Hugging Face ``LlamaModel`` / ``Qwen2Model`` /
   Qwen2.5-VL language model called with ``inputs_embeds=`` and a custom 4-D float
   ``attention_mask=`` (transformers returns a 4-D mask as-is and adds it to the scores);
3. ``query_states(hidden, ctx) -> h_t``: the context representation the head reads;
4. ``action_loss(h_t, fine_tokens, batch)`` and ``act(h_t, fine_tokens)``: the backbone's own
   action head D_theta, conditioned on h_t and, when FINE is attached, on the processed FINE
   tokens; with ``fine_tokens=None`` it sees only h_t (the plain backbone).

5. what is backbone-specific around the model: ``action_chunk(cfg)`` (C of the batch),
   ``extend_positions`` (how FINE's S + 1 tokens extend the position ids: (B, L) for 1-D
   rotary models, (3, B, L) for Qwen2.5-VL's multimodal rotary index), ``to_command`` (the
   head's decision -> an environment command), ``parameter_groups`` ("lm", and "vision" for a
   trainable vision encoder, each with its own learning rate) and ``processor(cfg)`` (episode +
   observation -> inputs: tokenizer, frame encoding, the f_enc that gives FINE's semantic targets).

A real VLM adapter implements the same methods; nothing in ``FinePolicy``, the trainer, the
preparation pipeline or the agent depends on which backbone it drives (no ``if name == ...``
outside the ``BACKBONES`` table).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from finevln.core.batch import NavBatch


@dataclass
class Context:
    """The multimodal context of one batch, ready for the language model."""

    inputs_embeds: torch.Tensor  # (B, Lc, H) [instruction; history; current frame; queries]
    mask4d: torch.Tensor  # (B, 1, Lc, Lc) additive float, 0 = attend; causal with padding
    position_ids: torch.Tensor  # (B, Lc) int64, positions counting real tokens only
    valid: torch.Tensor  # (B, Lc) bool, True = real token
    visual_tokens: torch.Tensor  # (B, Nv, H) V_t, projected current-frame tokens (for the OAE)
    patch_features: torch.Tensor  # (B, Np, Df) X_t = f_enc(o_t), frozen (for QPool)
    query_index: torch.Tensor  # (Q,) int64 positions of the head's query tokens in the context
    # (B, Lc) bool or None: context columns FINE's tokens must not read, and whose positions they do
    # not continue after: teacher-forced targets in the context (a text-action head's answer tokens),
    # which FINE never sees at inference. None = FINE's tokens read the whole context.
    fine_blind: torch.Tensor | None = None

    @property
    def length(self) -> int:
        return int(self.inputs_embeds.shape[1])


@runtime_checkable
class Backbone(Protocol):
    """A VLN policy FINE can attach to (see the module docstring)."""

    hidden_size: int

    def encode_context(self, batch: NavBatch) -> Context: ...

    def run_lm(self, inputs_embeds: torch.Tensor, mask4d: torch.Tensor,
               position_ids: torch.Tensor | None = None) -> torch.Tensor: ...

    def query_states(self, hidden: torch.Tensor, ctx: Context) -> torch.Tensor: ...

    def attach_fine(self, num_tokens: int) -> None:
        """Give the head its conditioning on ``num_tokens`` processed FINE tokens."""

    def fit_to_data(self, dataset: Any) -> None:
        """Statistics the head needs from the training set, before training (class weights,
        waypoint normalisation); stored in buffers, so checkpoints carry them."""

    def action_loss(self, h_t: torch.Tensor, fine_tokens: torch.Tensor | None,
                    batch: NavBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(L_action, named parts for logging)."""

    def act(self, h_t: torch.Tensor, fine_tokens: torch.Tensor | None) -> Any:
        """Inference-time decision from the head (see each backbone)."""

    @classmethod
    def action_chunk(cls, cfg: Any) -> int:
        """C, the number of future actions / waypoints the head is trained on (a ``BackboneConfig``)."""

    @classmethod
    def processor(cls, cfg: Any, **kwargs: Any) -> "Processor":
        """The processor for this backbone's inputs (``kwargs``: tokenizer, tower, ...)."""

    def extend_positions(self, position_ids: torch.Tensor, extra: int) -> torch.Tensor:
        """Position ids for ``extra`` tokens appended after the context."""

    def to_command(self, decision: Any) -> "int | tuple[float, float, bool]":
        """``act``'s output for one sample -> a discrete ``Action`` id for ``NavEnv.step`` or
        ``(forward_m, turn_rad, stop)`` for ``NavEnv.move``."""

    def parameter_groups(self) -> dict[str, list[torch.nn.Parameter]]:
        """Trainable parameters by learning-rate group: "lm" (everything trained at lr_lm) and,
        for a backbone with a trainable vision encoder, "vision" (lr_vision; 0 freezes it)."""


@runtime_checkable
class Processor(Protocol):
    """Episode + observation -> a backbone's inputs. Preparation, the in-memory data source and
    the agent call it, so what training sees and what the agent feeds cannot drift apart."""

    name: str  # a key of ``PROCESSORS``; the prepared store records it (prepare.processor)
    tokenizer_identity: str  # recorded in the prepared store; a store of another processor is refused
    # True: f_enc is the embedded vision tower, given as ``tower=`` (the embedded processor); False:
    # the processor brings its own frozen f_enc (Qwen2.5-VL: the model directory's vision blocks), so
    # whoever runs a policy (the agent, an export, the in-memory data source) loads no tower for it
    needs_vision_tower: bool

    def instruction_ids(self, instruction: str) -> list[int]: ...

    def frame_features(self, rgb: Any) -> torch.Tensor:
        """(N, H, W, 3) uint8 -> (N, Np, Df) f_enc patch features the backbone reads, row-major on
        the patch grid FINE's boxes map onto."""

    @property
    def semantic_encoder(self) -> Any:
        """f_enc as a frame encoder (``encode(rgb)``, ``grid_hw``, ``feature_dim``, ``identity``):
        ``finevln prepare``'s semantic teacher; None when it is a tower the processor was not given."""

    @property
    def frame_source(self) -> str:
        """Where the frame features come from, in words (for messages naming both sides)."""

    @classmethod
    def from_prepare(cls, config: Any, *, load_tower: Any) -> "Processor":
        """Built by ``finevln prepare`` from its ``PrepareConfig`` (``load_tower()``: the embedded
        vision tower, loaded only if called); ``required_prepare_fields`` (dotted field -> hint)
        names what must be set for it."""


class TokenizerText:
    """``text_ids`` / ``instruction_ids`` of a processor with a Hugging Face ``tokenizer`` and
    ``max_instruction_tokens``: no special tokens (the backbone builds the prompt around them)."""

    tokenizer: Any
    max_instruction_tokens: int

    def text_ids(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def instruction_ids(self, instruction: str) -> list[int]:
        return list(self.tokenizer(instruction, add_special_tokens=False, truncation=True,
                                   max_length=self.max_instruction_tokens)["input_ids"])


class FrameEncoder:
    """A processor's own frozen f_enc in the shape of an embedded ``VisionTower``, for ``finevln
    prepare``'s semantic teacher: ``encode(rgb (N, H, W, 3) uint8) -> (N, Np, D)``, ``grid_hw``,
    ``feature_dim`` and ``identity`` (the processor's ``vision_identity``)."""

    def __init__(self, processor: Any) -> None:
        self.processor = processor

    @property
    def grid_hw(self) -> tuple[int, int]:
        return self.processor.grid_hw

    @property
    def feature_dim(self) -> int:
        return self.processor.feature_dim

    @property
    def identity(self) -> str:
        return self.processor.vision_identity

    def encode(self, rgb: Any) -> torch.Tensor:
        return self.processor.frame_features(rgb)


def causal_context_mask(valid: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, L) bool real-token mask -> (B, 1, L, L) additive causal mask with padding.

    Real rows see real columns up to themselves. Padding rows see every real column (their
    outputs are never read; a fully blocked row would make softmax produce NaN), and no row
    ever sees a padding column, so a mask extender can tell padding from context."""
    b, length = valid.shape
    causal = torch.ones(length, length, dtype=torch.bool, device=valid.device).tril()
    cols = valid[:, None, :]
    allowed = torch.where(valid[:, :, None], causal[None] & cols, cols.expand(b, length, length))
    zero = torch.zeros((), dtype=dtype, device=valid.device)
    blocked = torch.full((), torch.finfo(dtype).min, dtype=dtype, device=valid.device)
    return torch.where(allowed, zero, blocked).unsqueeze(1)


def real_positions(valid: torch.Tensor) -> torch.Tensor:
    """(B, L) bool -> (B, L) int64 positions that count real tokens only, so padding inside the
    sequence does not shift the rotary positions of what follows."""
    return (valid.long().cumsum(1) - 1).clamp(min=0)


def extend_positions(position_ids: torch.Tensor, extra: int) -> torch.Tensor:
    """Positions for ``extra`` tokens appended after the context, placed as text positions:
    continue after the largest position of each sample. (B, L) -> (B, L + extra); a
    multimodal rotary index (3, B, L) (Qwen2.5-VL's temporal / height / width) -> (3, B, L + extra),
    the three components equal on the new tokens as on any text token."""
    steps = torch.arange(1, extra + 1, device=position_ids.device, dtype=position_ids.dtype)
    if position_ids.ndim == 2:
        last = position_ids.max(dim=1, keepdim=True).values  # (B, 1)
        return torch.cat([position_ids, last + steps[None]], dim=1)
    if position_ids.ndim == 3:
        last = position_ids.amax(dim=(0, 2))  # (B,)
        new = (last[:, None] + steps[None]).unsqueeze(0).expand(position_ids.shape[0], -1, -1)
        return torch.cat([position_ids, new], dim=2)
    raise ValueError(f"position ids of shape {tuple(position_ids.shape)}: expected (B, L) or (3, B, L)")
