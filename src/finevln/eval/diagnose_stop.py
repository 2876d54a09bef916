"""Does a trained continuous-trajectory policy know when to stop? Teacher-forced stop
probabilities on evenly spread frames of the run's training and validation splits
(``finevln diagnose RUN`` on a continuous run).

The continuous head (InternVLA-N1 DualVLN class) has a stop logit trained with a BCE whose
positives are the expert's STOP frames only (one per episode, ~2.4% of frames) and a positive
weight ``STOP_POS_WEIGHT`` (``backbones/continuous/modeling.py``); at test time it stops above
``stop_threshold``. This prints, per split: p(stop) at the expert's STOP frames and at the other
frames (mean and quantiles), the share of each above the threshold, the AUROC of p(stop) for
"the expert stops here", and p(stop) over the last steps before the expert's STOP. A stop head
whose STOP-frame probabilities sit below the threshold never stops in closed loop however well
it ranks the frames. Prints Markdown, then (``finevln.eval.diagnose``) one JSON line. Nothing is
written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable


def stop_probabilities(policy, dataset, samples: int, batch: int = 64):
    """(p(stop), expert stops, steps before the episode's last frame) on evenly spread frames."""
    import torch

    from finevln.train.loop import collate_of

    n = min(len(dataset), samples)
    idx = torch.linspace(0, len(dataset) - 1, n).long().tolist()
    frames = getattr(dataset, "prepared", dataset)  # what knows each frame's place in its episode
    probs, stops, to_go = [], [], []
    with torch.no_grad():
        for k in range(0, n, batch):
            items = [dataset[i] for i in idx[k : k + batch]]
            b = collate_of(dataset)(items)
            probs.append(policy.act(b)[1].float())  # the (trajectory, p(stop)) the agent acts on
            stops.append(b.stop.bool())
            to_go += [frames.steps_to_go(i) for i in idx[k : k + batch]]
    return torch.cat(probs), torch.cat(stops), torch.tensor(to_go)


def auroc(scores, labels) -> float:
    """Probability that a random positive outscores a random negative (ties count half)."""
    import torch

    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if not n_pos or not n_neg:
        return float("nan")
    # Mann-Whitney U from mid-ranks (ties share their mean rank): no P x N matrix
    s = scores.double()
    order = torch.argsort(s)
    ranks = torch.empty_like(s)
    ranks[order] = torch.arange(1, len(s) + 1, dtype=torch.float64)
    uniq, inverse = torch.unique(s, return_inverse=True)
    mid = torch.zeros(len(uniq), dtype=torch.float64).index_add_(0, inverse, ranks)
    mid /= torch.bincount(inverse, minlength=len(uniq)).double()
    u = float(mid[inverse][labels].sum()) - n_pos * (n_pos + 1) / 2
    return u / (n_pos * n_neg)


def summarise(p, stop, to_go, threshold: float) -> dict:
    import torch

    def q(x):
        return {f"q{int(100 * v)}": float(torch.quantile(x, v)) for v in (0.1, 0.5, 0.9)} if len(x) else {}

    near = {str(k): float(p[to_go == k].mean()) for k in range(0, 6) if (to_go == k).any()}
    return {"frames": int(len(p)), "stop_frames": int(stop.sum()),
            "p_stop_at_stop": {"mean": float(p[stop].mean()) if stop.any() else float("nan"), **q(p[stop])},
            "p_stop_elsewhere": {"mean": float(p[~stop].mean()), **q(p[~stop])},
            "above_threshold_at_stop": float((p[stop] > threshold).float().mean()) if stop.any() else float("nan"),
            "above_threshold_elsewhere": float((p[~stop] > threshold).float().mean()),
            "auroc": auroc(p, stop), "p_stop_by_steps_to_go": near}


def diagnose_stop(run: str | Path, cfg, ckpt: Path, policy, train_set, val_set, samples: int,
                  emit: Callable[[str], None]) -> dict[str, Any]:
    """The stop head's Markdown table (to ``emit``) and its numbers, per split, of a loaded run."""
    from finevln.backbones.continuous.modeling import ContinuousPolicy

    if cfg.data.source != "store":
        raise ValueError(f"{ckpt}: data.source={cfg.data.source!r}; this diagnosis reads a prepared store (data.source=store)")
    if not isinstance(policy.backbone, ContinuousPolicy):
        raise ValueError(f"{ckpt}: backbone {cfg.backbone.name!r}; the diagnosis is for the discrete policy "
                         "or a continuous-trajectory policy")
    from finevln.backbones.continuous.modeling import STOP_POS_WEIGHT

    head = cfg.backbone.continuous
    out: dict = {"run": str(run), "stop_threshold": head.stop_threshold, "stop_pos_weight": STOP_POS_WEIGHT}
    emit(f"# stop head of {run} (threshold {head.stop_threshold}, pos_weight {STOP_POS_WEIGHT})\n")
    emit("| split | frames | STOP frames | p(stop) at STOP: mean / median | elsewhere: mean / q90 | "
         "> threshold at STOP | > threshold elsewhere | AUROC |")
    emit("|---|---|---|---|---|---|---|---|")
    for name, ds in (("train", train_set), ("val", val_set)):
        if ds is None:
            continue
        s = summarise(*stop_probabilities(policy, ds, samples), head.stop_threshold)
        out[name] = s
        a, e = s["p_stop_at_stop"], s["p_stop_elsewhere"]
        emit(f"| {name} | {s['frames']} | {s['stop_frames']} | {a['mean']:.3f} / {a.get('q50', float('nan')):.3f} | "
             f"{e['mean']:.3f} / {e['q90']:.3f} | {100 * s['above_threshold_at_stop']:.1f}% | "
             f"{100 * s['above_threshold_elsewhere']:.1f}% | {s['auroc']:.3f} |")
    for name in ("train", "val"):
        if name in out:
            near = ", ".join(f"{k}: {v:.3f}" for k, v in out[name]["p_stop_by_steps_to_go"].items())
            emit(f"\n{name}: mean p(stop) by steps before the expert's STOP: {near}")
    return out
