"""The demo's plots: training curves of every loss term, SR/SPL by method, and top-down
trajectories of several agents on the same episodes (landmarks, reference path, start)."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

LOSS_TERMS = ("L_action", "L_exp", "L_imp", "loss")
GRADIENT_TERMS = ("gn_action", "gn_exp", "gn_imp")
WEIGHT_TERMS = ("w_a", "w_e", "w_i")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_csv(path: str | Path) -> list[dict[str, float]]:
    rows = []
    with open(path) as f:
        for r in csv.DictReader(f):
            rows.append({k: float(v) for k, v in r.items() if v not in ("", None)})
    return rows


def training_curves(runs: dict[str, str | Path], path: str | Path) -> Path:
    """One panel per loss term (and the schedule's weights), one line per run."""
    plt = _plt()
    data = {name: read_csv(Path(d) / "metrics.csv") for name, d in runs.items() if (Path(d) / "metrics.csv").is_file()}
    terms = [t for t in (*LOSS_TERMS, "lr_lm") if any(t in r for rows in data.values() for r in rows)]
    panels = terms + ["weights"]
    if any("gn_action" in r for rows in data.values() for r in rows):
        panels.append("gradients")
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2), squeeze=False)
    for ax, term in zip(axes[0], panels):
        for name, rows in data.items():
            if term == "weights":
                for w, style in zip(WEIGHT_TERMS, ("-", "--", ":")):
                    pts = [(r["step"], r[w]) for r in rows if w in r]
                    if pts:
                        ax.plot(*zip(*pts), style, label=f"{name} {w}")
                continue
            if term == "gradients":  # per-term gradient norms into the shared backbone (gradient balance)
                for g, style in zip(GRADIENT_TERMS, ("-", "--", ":")):
                    pts = [(r["step"], r[g]) for r in rows if g in r]
                    if pts:
                        ax.plot(*zip(*pts), style, marker=".", label=f"{name} {g}")
                continue
            pts = [(r["step"], r[term]) for r in rows if term in r and not math.isnan(r[term])]
            if pts:
                steps, values = (np.asarray(v, dtype=float) for v in zip(*pts))
                if term in LOSS_TERMS and len(values) >= 10:  # per-batch values are noisy: raw faint, mean of 10 bold
                    line, = ax.plot(steps, values, alpha=0.25, linewidth=0.8)
                    k = 10
                    smooth = np.convolve(values, np.ones(k) / k, mode="valid")
                    ax.plot(steps[k - 1:], smooth, color=line.get_color(), label=f"{name} (mean of {k} logs)")
                else:
                    ax.plot(steps, values, label=name)
        titles = {"weights": "loss weights (w_a, w_e, w_i)", "gradients": "backbone grad norms"}
        ax.set_title(titles.get(term, term))
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        if (term in LOSS_TERMS and term != "L_imp") or term == "gradients":
            ax.set_yscale("log")
    fig.tight_layout()
    return _save(fig, path)


def metric_bars(results: dict[str, dict[str, Any]], path: str | Path, metrics: Sequence[str] = ("SR", "SPL", "OS", "nDTW")) -> Path:
    plt = _plt()
    names = list(results)
    x = np.arange(len(metrics))
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(metrics), 3.4))
    for i, name in enumerate(names):
        vals = [100 * float(results[name][m]) for m in metrics]
        bars = ax.bar(x + (i - (len(names) - 1) / 2) * width, vals, width, label=f"{name} (n={results[name]['episodes']})")
        ax.bar_label(bars, fmt="%.0f", fontsize=7)
    ax.set_xticks(x, metrics)
    ax.set_ylabel("% on val_unseen")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def trajectories(data_root: str | Path, split: str, episode_ids: Sequence[str], agents: dict[str, list[dict[str, Any]]],
                 path: str | Path) -> Path:
    """Top-down maps: rooms, landmarks, the reference path and the start (``draw_topdown``), with
    each agent's trajectory from its evaluation records (``trajectory`` = [[x, z], ...])."""
    from finevln.datasets.reader import open_dataset
    from finevln.datasets.vlnce import default_success_distance
    from finevln.datasets.scenes import load_scene
    from finevln.envs.miniworld.topdown import draw_topdown

    plt = _plt()
    dataset = open_dataset(data_root, split)
    episodes = {e.episode_id: e for e in dataset.episodes}
    by_agent = {name: {r["episode_id"]: r for r in rows} for name, rows in agents.items()}
    fig, axes = plt.subplots(1, len(episode_ids), figsize=(4.2 * len(episode_ids), 4.4), squeeze=False)
    colours = ("tab:red", "tab:blue", "tab:green", "tab:purple")
    for ax, eid in zip(axes[0], episode_ids):
        ep = episodes[eid]
        draw_topdown(ax, load_scene(data_root, ep.scene_id), reference_path=ep.reference_path,
                     start=ep.start_position, start_yaw=ep.start_yaw, goal=ep.goal_position,
                     success_distance=default_success_distance(data_root), landmark_ids=ep.landmark_ids)
        for (name, recs), colour in zip(by_agent.items(), colours):
            rec = recs.get(eid)
            if rec is None:
                continue
            xy = np.asarray(rec["trajectory"], dtype=float)
            status = "success" if rec["SR"] else f"fail, NE {rec['NE']:.1f} m"
            ax.plot(xy[:, 0], xy[:, 1], "-", color=colour, lw=1.6, alpha=0.85, label=f"{name} ({status})")
            ax.plot(xy[-1, 0], xy[-1, 1], "x", color=colour, ms=8)
        ax.set_title(_wrap(ep.instruction, 48), fontsize=7)
        ax.legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    return _save(fig, path)


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)[:4])


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
