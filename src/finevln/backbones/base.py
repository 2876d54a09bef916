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

A real VLM adapter implements the same five methods; nothing in ``FinePolicy`` or the
trainer depends on which backbone it drives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from finevln.data.batch import NavBatch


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
    """Positions for ``extra`` tokens appended after the context: continue after the last."""
    last = position_ids.max(dim=1, keepdim=True).values
    steps = torch.arange(1, extra + 1, device=position_ids.device, dtype=position_ids.dtype)
    return torch.cat([position_ids, last + steps[None]], dim=1)
