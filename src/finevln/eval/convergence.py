"""Is the policy under-trained? Two parts of ``finevln diagnose`` (and of the experiment runner's
diagnosis) for a discrete policy:

- ``action NLL``: the expert action's teacher-forced NLL on evenly spread frames of the training
  and validation splits, next to the NLL of predicting the action marginal alone (the expert
  actions' frequencies over the run's training frames, computed from the data: about 1.02 nats
  on the embedded default). A policy at the marginal's NLL has learnt nothing but the action
  frequencies; a train NLL far below the validation NLL is over-fitting; both near the marginal
  is under-fitting.
- ``convergence`` (``DiagnoseOptions.convergence``): the same NLLs and the closed-loop SR / OS
  of every checkpoint the run kept (``train.keep_steps`` keeps a checkpoint at each of those
  update counts), so the update count is read off a curve instead of assumed. Each checkpoint's
  closed-loop evaluation goes to ``RUN/convergence/step_XXXXXXXX/eval_<split>`` (resumable, as
  every evaluation); the last checkpoint reuses the run's own evaluation when it is given.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

from finevln.eval.frames import ACTIONS


def action_marginal(dataset) -> list[float]:
    """The expert actions' frequencies over every frame of ``dataset`` (its ``action_counts``)."""
    counts = [float(c) for c in dataset.action_counts().tolist()]
    total = sum(counts)
    if not total:
        raise ValueError("no expert actions to take the marginal of")
    return [c / total for c in counts]


def action_nll(policy, dataset, samples: int, marginal: list[float], batch: int = 64) -> dict[str, float]:
    """Teacher-forced accuracy and expert-action NLL of ``policy`` on ``min(len, samples)`` evenly
    spread frames of ``dataset``, and the NLL of the ``marginal`` on the same frames."""
    import torch

    from finevln.eval.frames import spread_batches

    n = min(len(dataset), samples)
    log_marginal = torch.tensor([math.log(max(p, 1e-12)) for p in marginal], dtype=torch.float64)
    nll = marginal_nll = correct = 0.0
    with torch.no_grad():
        for b in spread_batches(dataset, samples, batch):
            target = b.action.view(-1)
            logits = policy.backbone.logits(*policy.encode(b))[:, 0].float()  # (B, A)
            nll += float(torch.nn.functional.cross_entropy(logits, target, reduction="sum"))
            marginal_nll -= float(log_marginal[target].sum())
            correct += float((logits.argmax(-1) == target).sum())
    return {"frames": n, "nll": nll / n, "marginal_nll": marginal_nll / n, "accuracy": correct / n}


def nll_section(policy, train_set, val_set, samples: int, out: dict, emit: Callable[[str], None]) -> None:
    """``out["action_nll"]``: train and val NLL next to the marginal's (see the module docstring)."""
    marginal = action_marginal(train_set)
    res = {name: action_nll(policy, ds, samples, marginal) for name, ds in (("train", train_set), ("val", val_set))
           if ds is not None}
    emit("## expert-action NLL (teacher forcing) against the action marginal\n")
    emit("marginal (training frames): " + ", ".join(f"{a} {100 * p:.1f}%" for a, p in zip(ACTIONS, marginal)) + "\n")
    emit("| split | frames | NLL | marginal's NLL | accuracy |\n|---|---|---|---|---|")
    for name, v in res.items():
        emit(f"| {name} | {v['frames']} | {v['nll']:.3f} | {v['marginal_nll']:.3f} | {100 * v['accuracy']:.1f}% |")
    emit("")
    out["action_nll"] = {**res, "marginal": marginal}


def kept_checkpoints(run: str | Path) -> list[Path]:
    """The complete checkpoints of run directory ``run`` (weights, config and meta), oldest first;
    a checkpoint directory is returned as it is."""
    from finevln.train.checkpoint import CONFIG_FILE, META_FILE, MODEL_FILE, checkpoint_dir

    run = Path(run)
    if (run / MODEL_FILE).is_file():
        return [run]
    return sorted(p for p in checkpoint_dir(run).glob("step_*")
                  if all((p / f).is_file() for f in (MODEL_FILE, CONFIG_FILE, META_FILE)))


def closed_loop_of(rows: list[dict[str, Any]]) -> dict[str, float]:
    """SR and OS of an evaluation's per-episode records."""
    n = len(rows)
    return {"episodes": n, "SR": sum(r["SR"] for r in rows) / n if n else float("nan"),
            "OS": sum(r["OS"] for r in rows) / n if n else float("nan")}


def convergence_curve(run: str | Path, train_set, val_set, samples: int,
                      closed_loop: Callable[[Path, Path], list[dict[str, Any]]] | None,
                      eval_split: str, final_eval_dir: Path | None = None) -> list[dict[str, Any]]:
    """One row per kept checkpoint: its update count, train / val NLL and the marginal's, and
    (with ``closed_loop(checkpoint, out_dir) -> per-episode records``) the closed-loop SR / OS on
    ``eval_split``. The last checkpoint reads ``final_eval_dir``'s records where it has them."""
    from finevln.eval.agent import load_checkpoint_policy
    from finevln.eval.evaluator import load_results

    marginal = action_marginal(train_set)
    ckpts = kept_checkpoints(run)
    rows = []
    for k, ckpt in enumerate(ckpts):
        _, _, meta, _, policy = load_checkpoint_policy(ckpt)
        policy.eval()
        row: dict[str, Any] = {"step": int(meta.get("step", 0)), "checkpoint": str(ckpt)}
        for name, ds in (("train", train_set), ("val", val_set)):
            if ds is not None:
                v = action_nll(policy, ds, samples, marginal)
                row.update({f"{name}_nll": v["nll"], f"{name}_marginal_nll": v["marginal_nll"],
                            f"{name}_accuracy": v["accuracy"]})
        if closed_loop is not None:
            reuse = final_eval_dir is not None and k == len(ckpts) - 1 and final_eval_dir.is_dir()
            records = load_results(final_eval_dir) if reuse else []
            if not records:
                records = closed_loop(ckpt, Path(run) / "convergence" / ckpt.name / f"eval_{eval_split}")
            row.update(closed_loop_of(records))
        rows.append(row)
    return rows


def convergence_section(run: str | Path, train_set, val_set, samples: int,
                        closed_loop: Callable[[Path, Path], list[dict[str, Any]]] | None, eval_split: str,
                        final_eval_dir: Path | None, out: dict, emit: Callable[[str], None]) -> None:
    rows = convergence_curve(run, train_set, val_set, samples, closed_loop, eval_split, final_eval_dir)
    emit(f"## convergence ({len(rows)} kept checkpoints; closed loop on {eval_split})\n")
    emit(convergence_markdown(rows))
    emit("")
    out["convergence"] = rows


def convergence_markdown(rows: list[dict[str, Any]]) -> str:
    def num(v: Any, fmt: str) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

    lines = ["| updates | train NLL | val NLL | marginal's NLL (val) | val accuracy | SR | OS | episodes |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['step']} | {num(r.get('train_nll'), '.3f')} | {num(r.get('val_nll'), '.3f')} | "
                     f"{num(r.get('val_marginal_nll', r.get('train_marginal_nll')), '.3f')} | "
                     f"{num(100 * r['val_accuracy'] if 'val_accuracy' in r else None, '.1f')} | "
                     f"{num(100 * r['SR'] if 'SR' in r else None, '.1f')} | {num(100 * r['OS'] if 'OS' in r else None, '.1f')} | "
                     f"{r.get('episodes', '-')} |")
    return "\n".join(lines)


def convergence_table(rows: list[dict[str, Any]]) -> str:
    """The report's convergence curves: one block per summary row whose diagnosis has one."""
    parts = []
    for r in rows:
        curve = (r.get("diagnosis") or {}).get("convergence")
        if curve:
            parts += [f"**{r['row']}** (seed {r['seed']})", "", convergence_markdown(curve), ""]
    return "\n".join(parts)


def evaluator_closed_loop(data_root: str | Path, split: str, *, limit: int | None = None, max_steps: int | None = None,
                          workers: int = 1, progress: bool = False) -> Callable[[Path, Path], list[dict[str, Any]]]:
    """``closed_loop`` for ``convergence_curve``: ``finevln eval`` of a checkpoint on ``split``
    (the first ``limit`` episodes), resumed where its output folder has episodes already."""
    def run(ckpt: Path, out_dir: Path) -> list[dict[str, Any]]:
        from finevln.eval.evaluator import AgentSpec, EvalSettings, evaluate, load_results

        evaluate(data_root, split, out_dir, AgentSpec("checkpoint", str(ckpt)), workers=workers,
                 settings=EvalSettings(max_steps=max_steps), limit=limit, progress=progress)
        return load_results(out_dir)

    return run
