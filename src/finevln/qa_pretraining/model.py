"""The temporary answer head and the question-answering forward pass through the small VLM.

The question is read where the instruction is read (the instruction tokens), the frames where
the history and current frame are, and the answer comes from the mean of the head-query
states h_t, the same states the navigation head reads, so grounding learnt here is grounding
in the representation the policy acts on. The head itself is a training-only part: never
exported, never used by the navigation head.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from finevln.qa_pretraining.bank import GroundingBank, type_answer_mask
from finevln.qa_pretraining.questions import ANSWERS, QUESTION_TYPES


class AnswerHead(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(hidden)
        self.proj = nn.Linear(hidden, len(ANSWERS))
        self.register_buffer("valid", type_answer_mask(), persistent=False)

    def forward(self, pooled: torch.Tensor, qtypes: torch.Tensor) -> torch.Tensor:
        """(B, H) pooled query states, (B,) type ids -> (B, n_answers) logits, answers a type
        cannot give masked out."""
        logits = self.proj(self.norm(pooled))
        return logits.masked_fill(~self.valid[qtypes], torch.finfo(logits.dtype).min)


def query_state(vlm: Any, batch: Any) -> torch.Tensor:
    """The mean head-query state (B, H) of the small VLM over a question batch."""
    ctx = vlm.encode_context(batch)
    hidden = vlm.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids)
    return vlm.query_states(hidden, ctx).mean(1)


def qa_loss(vlm: Any, head: AnswerHead, batch: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """(cross-entropy over the answers, accuracy) of one question batch."""
    logits = head(query_state(vlm, batch), batch.qtypes)
    loss = nn.functional.cross_entropy(logits.float(), batch.answers)
    acc = (logits.argmax(-1) == batch.answers).float().mean()
    return loss, acc


def qa_step(vlm: Any, head: AnswerHead, batch: Any, opt: torch.optim.Optimizer, params: list[torch.Tensor],
            clip: float = 1.0) -> tuple[float, float]:
    """One optimiser step on a question batch (gradient clipped to ``clip``): (loss, accuracy)."""
    loss, acc = qa_loss(vlm, head, batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()
    return float(loss.detach()), float(acc)


@torch.no_grad()
def evaluate_qa(vlm: Any, head: AnswerHead, bank: GroundingBank, history_frames: int, device: torch.device,
                batch_size: int = 128, limit: int = 0) -> dict[str, dict[str, float]]:
    """Accuracy per question type on ``bank`` (all of it, or its first ``limit`` questions),
    next to the majority answer's share: {type: {accuracy, majority, n}}."""
    was = vlm.training
    vlm.eval()
    head.eval()
    n = len(bank) if not limit else min(limit, len(bank))
    right = torch.zeros(len(QUESTION_TYPES))
    seen = torch.zeros(len(QUESTION_TYPES))
    for start in range(0, n, batch_size):
        idx = torch.arange(start, min(n, start + batch_size))
        b = bank.batch(idx, history_frames, device)
        pred = head(query_state(vlm, b), b.qtypes).argmax(-1)
        ok = (pred == b.answers).float().cpu()
        t = b.qtypes.cpu()
        right.index_add_(0, t, ok)
        seen.index_add_(0, t, torch.ones_like(ok))
    vlm.train(was)
    head.train(was)
    answers, types = bank.answers[:n], bank.qtypes[:n]
    majority = {q: float(torch.bincount(answers[types == i], minlength=len(ANSWERS)).max()) / max(1, int(seen[i]))
                for i, q in enumerate(QUESTION_TYPES) if seen[i] > 0}
    return {q: {"accuracy": float(right[i] / seen[i]), "majority": majority[q], "n": int(seen[i])}
            for i, q in enumerate(QUESTION_TYPES) if seen[i] > 0}
