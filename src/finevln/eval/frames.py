"""What the diagnosis parts share: the action names of their tables and the evenly spread frames
of a split they are computed on (``finevln.eval.diagnose``, ``finevln.eval.convergence``)."""

from __future__ import annotations

from finevln.core.actions import Action

ACTIONS = tuple(a.name.removeprefix("MOVE_").removeprefix("TURN_") for a in Action)  # STOP, FORWARD, LEFT, RIGHT


def spread_batches(dataset, samples: int, batch: int):
    """Batches of ``min(len(dataset), samples)`` frames evenly spread over the split."""
    import torch

    from finevln.train.loop import collate_of

    n = min(len(dataset), samples)
    idx = torch.linspace(0, len(dataset) - 1, n).long().tolist()
    for k in range(0, n, batch):
        yield collate_of(dataset)([dataset[i] for i in idx[k : k + batch]])
