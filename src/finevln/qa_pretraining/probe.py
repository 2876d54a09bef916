"""How much grounding does a policy's head-query state hold? A linear probe.

The small VLM's mean head-query state (the state the navigation head reads) is computed,
frozen, for grounding questions of the training houses' bank and of the held-out bank
(val_unseen houses); one multinomial logistic regression per question type is fitted on the
first and scored on the second. Pretraining should raise it; navigation fine-tuning that
erases the grounding lowers it (docs/grounding.md, "The probe", has
the measured figures).
"""

from __future__ import annotations

from typing import Any

import torch

from finevln.qa_pretraining.bank import GroundingBank
from finevln.qa_pretraining.model import query_state
from finevln.qa_pretraining.questions import ANSWERS, QUESTION_TYPES


@torch.no_grad()
def query_features(vlm: Any, bank: GroundingBank, history_frames: int, limit: int, batch_size: int = 128) -> torch.Tensor:
    vlm.eval()
    n = min(limit, len(bank))
    out = [query_state(vlm, bank.batch(torch.arange(s, min(n, s + batch_size)), history_frames)).float()
           for s in range(0, n, batch_size)]
    return torch.cat(out, 0)


def linear_probe(vlm: Any, train_bank: GroundingBank, test_bank: GroundingBank, history_frames: int,
                 train_limit: int = 3000, test_limit: int = 2100, steps: int = 300, weight_decay: float = 1e-3,
                 seed: int = 0) -> dict[str, dict[str, float]]:
    """Per question type: the probe's held-out accuracy, the majority answer's share, n."""
    xtr = query_features(vlm, train_bank, history_frames, train_limit)
    xte = query_features(vlm, test_bank, history_frames, test_limit)
    mean, std = xtr.mean(0), xtr.std(0).clamp(min=1e-6)
    xtr, xte = (xtr - mean) / std, (xte - mean) / std
    ytr, tte = train_bank.answers[: len(xtr)], train_bank.qtypes[: len(xtr)]
    yte, tt = test_bank.answers[: len(xte)], test_bank.qtypes[: len(xte)]
    out: dict[str, dict[str, float]] = {}
    gen = torch.Generator().manual_seed(seed)
    for i, q in enumerate(QUESTION_TYPES):
        a, b = tte == i, tt == i
        if not a.any() or not b.any():
            continue
        w = torch.zeros(xtr.shape[1], len(ANSWERS), requires_grad=True)
        bias = (torch.randn(len(ANSWERS), generator=gen) * 0).requires_grad_()
        opt = torch.optim.Adam([w, bias], lr=0.05)
        for _ in range(steps):
            loss = torch.nn.functional.cross_entropy(xtr[a] @ w + bias, ytr[a]) + weight_decay * (w ** 2).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            acc = float(((xte[b] @ w + bias).argmax(-1) == yte[b]).float().mean())
        majority = float(torch.bincount(yte[b], minlength=len(ANSWERS)).max()) / int(b.sum())
        out[q] = {"probe_accuracy": acc, "majority": majority, "n": int(b.sum())}
    return out
