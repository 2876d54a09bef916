"""``FinePolicy``: a backbone with FINE attached (or not), the composition the trainer drives.

Eq. (fine_forward) then Eq. (fine_action): context -> FINE's S + 1 tokens (make_tokens) ->
[context; tokens] under the token-isolation mask (extend_attention_mask) -> the backbone's
language model -> split into h_t and the processed FINE tokens -> the backbone's own action
loss, plus FINE's auxiliary losses from the processed tokens. With ``fine=None`` the same code
path runs the plain backbone: no tokens, the context mask unchanged, the head sees only h_t.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from finevln.backbones.base import Backbone
from finevln.core.batch import NavBatch


@dataclass
class PolicyOutput:
    action_loss: torch.Tensor  # L_action (scalar)
    aux: dict[str, torch.Tensor]  # {"exp": L_exp, "imp": L_imp}; zeros when FINE is off
    parts: dict[str, torch.Tensor] = field(default_factory=dict)  # logged extras (accuracy, ...)
    h_t: torch.Tensor | None = None  # (B, Q, H)
    fine_tokens: torch.Tensor | None = None  # (B, n, H) processed E~exp, e~imp

    def logs(self) -> dict[str, torch.Tensor]:
        """The output's terms by the names the trainer logs them under (lerobot's ``(loss, logs)``):
        L_action, L_exp and L_imp (zeros without FINE), then the backbone's extras."""
        return {"L_action": self.action_loss, **{f"L_{k}": v for k, v in self.aux.items()}, **self.parts}


class FinePolicy(nn.Module):
    def __init__(self, backbone: Backbone, fine: nn.Module | None = None) -> None:
        super().__init__()
        self.backbone = backbone
        self.fine = fine
        if fine is not None:
            backbone.attach_fine(int(fine.num_tokens))

    @property
    def num_fine_tokens(self) -> int:
        return 0 if self.fine is None else int(self.fine.num_tokens)

    def encode(self, batch: NavBatch) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(h_t (B, Q, H), processed FINE tokens (B, n, H) or None)."""
        ctx = self.backbone.encode_context(batch)
        if self.fine is None or self.num_fine_tokens == 0:
            hidden = self.backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids)
            return self.backbone.query_states(hidden, ctx), None
        tokens = self.fine.make_tokens(
            batch.landmark_text, batch.landmark_valid, ctx.visual_tokens, ctx.patch_features,
            batch.current_boxes, batch.current_boxes_valid,
        )  # (B, n, H): [E^exp_t; e^imp_t]
        n = tokens.shape[1]
        inputs = torch.cat([ctx.inputs_embeds, tokens.to(ctx.inputs_embeds.dtype)], dim=1)
        mask = self.fine.extend_attention_mask(ctx.mask4d)  # token isolation, (B, 1, Lc+n, Lc+n)
        positions = self.backbone.extend_positions(ctx.position_ids, n)
        if ctx.fine_blind is not None:  # teacher-forced targets: FINE's rows neither read them nor count them
            mask = mask.clone()
            blind = ctx.fine_blind[:, None, None, :]
            mask[:, :, ctx.length:, : ctx.length] = mask[:, :, ctx.length:, : ctx.length].masked_fill(
                blind, torch.finfo(mask.dtype).min)
            seen = ctx.position_ids.masked_fill(ctx.fine_blind.expand_as(ctx.position_ids), 0)
            positions = torch.cat([ctx.position_ids, self.backbone.extend_positions(seen, n)[..., ctx.length:]], dim=-1)
        hidden = self.backbone.run_lm(inputs, mask, positions)
        context_hidden, fine_hidden = hidden[:, : ctx.length], hidden[:, ctx.length :]
        return self.backbone.query_states(context_hidden, ctx), fine_hidden

    def forward(self, batch: NavBatch, phase: int = 1) -> PolicyOutput:
        h_t, fine_tokens = self.encode(batch)
        action_loss, parts = self.backbone.action_loss(h_t, fine_tokens, batch)
        zero = action_loss.new_zeros(())
        aux = {"exp": zero, "imp": zero}
        if fine_tokens is not None and self.fine.cfg.trains_aux:
            if batch.fine is None:
                raise ValueError(f"fine.method={self.fine.cfg.method} trains L_exp and L_imp but the batch has no "
                                 "FineTargets: the data source must provide future supervision (a prepared store), "
                                 "or set fine.method=baseline")
            aux = {**aux, **self.fine.aux_losses(fine_tokens, batch.fine, phase, batch.landmark_valid)}
        return PolicyOutput(action_loss=action_loss, aux=aux, parts=parts, h_t=h_t, fine_tokens=fine_tokens)

    @torch.no_grad()
    def act(self, batch: NavBatch, **kwargs: Any) -> Any:
        h_t, fine_tokens = self.encode(batch)
        return self.backbone.act(h_t, fine_tokens, **kwargs)

    @torch.no_grad()
    def sample(self, batch: NavBatch, generator: torch.Generator) -> Any:
        """A decision drawn from the head's distribution (the backbone's ``sample``, where it has
        one: the embedded heads), in ``act``'s form."""
        if not callable(getattr(self.backbone, "sample", None)):
            raise ValueError(f"the {type(self.backbone).__name__} backbone cannot sample its actions; use greedy ones")
        h_t, fine_tokens = self.encode(batch)
        return self.backbone.sample(h_t, fine_tokens, generator)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by learning-rate group: the backbone's own groups ("lm", and
        "vision" where it has a trainable vision encoder) and "fine" (FINE's modules and the
        head's FINE readout, which the backbone owns but trains at FINE's rate)."""
        readout = getattr(self.backbone, "fine_readout", None)
        readout_ids = {id(p) for p in readout.parameters()} if readout is not None else set()
        groups: dict[str, list[nn.Parameter]] = {}
        fine: list[nn.Parameter] = []
        for name, params in self.backbone.parameter_groups().items():
            groups[name] = [p for p in params if id(p) not in readout_ids]
            fine += [p for p in params if id(p) in readout_ids]
        if self.fine is not None:
            fine += [p for p in self.fine.parameters() if p.requires_grad]
        groups["fine"] = fine
        return groups
