"""Tables and plots from experiment rows (``results/<experiment>/summary.json``).

A row is one trained-and-evaluated run: ``policy, budget, method, seed, episodes`` and the
VLN-CE metrics. Statistics:
- mean and 95% confidence interval over seeds (Student t, ``n - 1`` degrees of freedom);
- the paired FINE-minus-baseline difference per budget and policy (pairs share a seed, so
  both runs saw the same subset, initialisation seed and data order), with its own t interval;
- the share of the 100 -> 70 SR loss that FINE recovers:
  (SR_FINE(70) - SR_base(70)) / (SR_base(100) - SR_base(70)), the paper's "about a third";
- the episode-level paired difference: both methods of a seed are evaluated on the same
  episodes, so the difference is taken per (seed, episode), and its 95% interval comes from
  a two-stage bootstrap (seeds with replacement, then episodes within each drawn seed). It
  uses the episode outcomes instead of only three seed means (the t interval over seed
  means has 2 degrees of freedom at 3 seeds), but with 3 seeds the seed stage is itself
  coarse. Per-episode results are read from each run's evaluation and kept in
  ``episodes.jsonl`` next to the report.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

REPORT_METRICS = ("NE", "OS", "SR", "SPL", "nDTW")
EPISODE_METRICS = ("SR", "SPL", "NE", "OS", "nDTW")
PAIRED_METRICS = ("SR", "SPL", "NE")
PERCENT_METRICS = {"OS", "SR", "SPL", "nDTW", "sDTW"}
BASELINE_METHODS = ("baseline", "control")


ROW_KEYS = ("policy", "budget", "method", "seed", "episodes")  # what every summary row holds, with REPORT_METRICS


def check_rows(rows: Any, where: str | Path) -> list[dict[str, Any]]:
    """``rows`` (a ``summary.json``) if it is a list of rows with every field a report reads
    (``ROW_KEYS`` and ``REPORT_METRICS``, numbers where numbers are meant); else ``ValueError``
    naming the file, the row and the field."""
    if not isinstance(rows, list):
        raise ValueError(f"{where}: expected a list of rows (objects with {', '.join(ROW_KEYS)} and the metrics), "
                         f"got a JSON {type(rows).__name__}")
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise ValueError(f"{where}: row {i}: expected an object, got a JSON {type(row).__name__}")
        name = f"row {i}" + (f" ({row['row']})" if isinstance(row.get("row"), str) else "")
        missing = [k for k in (*ROW_KEYS, *REPORT_METRICS) if k not in row]
        if missing:
            raise ValueError(f"{where}: {name}: no {', '.join(missing)}")
        for k in ("budget", "seed", "episodes", *REPORT_METRICS):
            if isinstance(row[k], bool) or not isinstance(row[k], (int, float)):
                raise ValueError(f"{where}: {name}: {k} must be a number, got {row[k]!r}")
    return rows


def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """(mean, half-width) of a Student-t interval; half-width is nan for one value."""
    from scipy import stats

    arr = np.asarray(values, dtype=np.float64)
    mean = float(arr.mean()) if arr.size else math.nan
    if arr.size < 2:
        return mean, math.nan
    sem = float(arr.std(ddof=1) / math.sqrt(arr.size))
    return mean, float(stats.t.ppf(0.5 + confidence / 2, arr.size - 1) * sem)


def _scale(metric: str) -> float:
    return 100.0 if metric in PERCENT_METRICS else 1.0


def _fmt(mean: float, half: float, metric: str) -> str:
    s = _scale(metric)
    if math.isnan(mean):
        return "-"
    if math.isnan(half):
        return f"{mean * s:.1f}" if s == 100 else f"{mean:.2f}"
    return f"{mean * s:.1f} ± {half * s:.1f}" if s == 100 else f"{mean:.2f} ± {half:.2f}"


def group_rows(rows: Iterable[dict[str, Any]], keys: Sequence[str]) -> dict[tuple, list[dict[str, Any]]]:
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[tuple(r[k] for k in keys)].append(r)
    return dict(groups)


def summary_table(rows: list[dict[str, Any]], keys: Sequence[str] = ("policy", "budget", "method")) -> str:
    """Markdown table: one line per (policy, budget, method), mean ± 95% CI over seeds."""
    header = [*keys, "seeds", "episodes", *REPORT_METRICS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    groups = group_rows(rows, keys)
    for key in sorted(groups, key=_sort_key):
        g = groups[key]
        cells = [str(k) for k in key] + [str(len({r["seed"] for r in g})), str(sum(int(r["episodes"]) for r in g))]
        for m in REPORT_METRICS:
            mean, half = t_interval([float(r[m]) for r in g])
            cells.append(_fmt(mean, half, m))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _sort_key(key: tuple) -> tuple:
    return tuple((-k if isinstance(k, (int, float)) else 0, str(k)) for k in key)


def paired_differences(
    rows: list[dict[str, Any]], method: str = "fine", baseline: str = "baseline", metrics: Sequence[str] = PAIRED_METRICS
) -> list[dict[str, Any]]:
    """FINE minus baseline per (policy, budget), paired by seed."""
    out = []
    by = group_rows(rows, ("policy", "budget"))
    for (policy, budget), g in sorted(by.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        base = {r["seed"]: r for r in g if r["method"] == baseline}
        meth = {r["seed"]: r for r in g if r["method"] == method}
        seeds = sorted(set(base) & set(meth))
        if not seeds:
            continue
        entry: dict[str, Any] = {"policy": policy, "budget": budget, "method": method, "baseline": baseline, "seeds": len(seeds)}
        for m in metrics:
            mean, half = t_interval([float(meth[s][m]) - float(base[s][m]) for s in seeds])
            entry[m] = mean
            entry[f"{m}_ci95"] = half
        out.append(entry)
    return out


def paired_table(diffs: list[dict[str, Any]], metrics: Sequence[str] = PAIRED_METRICS) -> str:
    header = ["policy", "budget", "comparison", "seeds", *[f"Δ{m}" for m in metrics]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for d in diffs:
        cells = [d["policy"], str(d["budget"]), f"{d['method']} − {d['baseline']}", str(d["seeds"])]
        cells += [_fmt(d[m], d[f"{m}_ci95"], m) for m in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_key(row: dict[str, Any]) -> str:
    return f"{row['row']}@{int(row['seed'])}" if "row" in row else f"{row['policy']}-{row['budget']}-{row['method']}@{row['seed']}"


def collect_episodes(rows: list[dict[str, Any]], cache: str | Path | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """{run key: {episode id: metrics}} from the evaluation each row was scored on
    (``eval_dir``, else ``run_dir/eval_<eval_split>``) where the run is on disk, else from ``cache`` (an ``episodes.jsonl`` written by
    ``write_episodes``)."""
    import json

    out: dict[str, dict[str, dict[str, float]]] = {}
    if cache is not None and Path(cache).is_file():
        for line in Path(cache).read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                out.setdefault(rec["run"], {})[rec["episode_id"]] = {m: float(rec[m]) for m in EPISODE_METRICS}
    for r in rows:
        # only the evaluation the row was scored on (not a --detector-at-inference or other-split one)
        eval_dir = r.get("eval_dir") or (Path(r["run_dir"]) / f"eval_{r.get('eval_split', 'val_unseen')}"
                                         if r.get("run_dir") else None)
        files = sorted(Path(eval_dir).glob("episodes.rank*.jsonl")) if eval_dir else []
        if not files:
            continue
        episodes: dict[str, dict[str, float]] = {}
        for f in files:
            for line in f.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except ValueError:
                    continue  # a torn last line of an unfinished evaluation
                episodes[rec["episode_id"]] = {m: float(rec[m]) for m in EPISODE_METRICS}
        out[run_key(r)] = episodes
    return out


def write_episodes(episodes: dict[str, dict[str, dict[str, float]]], path: str | Path) -> Path:
    import json

    from finevln.core.io import atomic_write_text

    lines = [json.dumps({"run": run, "episode_id": e, **m}, sort_keys=True)
             for run in sorted(episodes) for e, m in sorted(episodes[run].items())]
    atomic_write_text(Path(path), "\n".join(lines) + ("\n" if lines else ""))
    return Path(path)


def episode_paired_differences(
    rows: list[dict[str, Any]], episodes: dict[str, dict[str, dict[str, float]]], method: str = "fine",
    baseline: str = "baseline", metrics: Sequence[str] = PAIRED_METRICS, resamples: int = 10_000, seed: int = 0,
) -> list[dict[str, Any]]:
    """Per (policy, budget): the mean over seeds and episodes of (method - baseline) on the
    episodes both runs of a seed evaluated, with a 95% percentile interval of a two-stage
    bootstrap: seeds resampled with replacement, then episodes within each drawn seed, so the
    interval reflects training randomness (as far as the seeds show it) and episode sampling."""
    out = []
    rng = np.random.default_rng(seed)
    for (policy, budget), g in sorted(group_rows(rows, ("policy", "budget")).items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        base = {r["seed"]: episodes.get(run_key(r)) for r in g if r["method"] == baseline}
        meth = {r["seed"]: episodes.get(run_key(r)) for r in g if r["method"] == method}
        seeds = [s for s in sorted(set(base) & set(meth)) if base[s] and meth[s]]
        if not seeds:
            continue
        ids = sorted(set.intersection(*[set(base[s]) & set(meth[s]) for s in seeds]))
        if not ids:
            continue
        entry: dict[str, Any] = {"policy": policy, "budget": budget, "method": method, "baseline": baseline,
                                 "seeds": len(seeds), "episodes": len(ids)}
        draws = _bootstrap_draws(rng, len(seeds), len(ids), resamples)
        for m in metrics:
            d = np.array([[meth[s][e][m] - base[s][e][m] for e in ids] for s in seeds])  # (seeds, episodes)
            entry[m] = float(d.mean())
            entry[f"{m}_lo"], entry[f"{m}_hi"] = _two_stage_interval(d, draws)
        out.append(entry)
    return out


def _bootstrap_draws(rng: np.random.Generator, n_seeds: int, n_episodes: int, resamples: int):
    return rng.integers(0, n_seeds, size=(resamples, n_seeds)), rng.integers(0, n_episodes, size=(resamples, n_seeds, n_episodes))


def _two_stage_interval(d: np.ndarray, draws) -> tuple[float, float]:
    """95% percentile interval of the mean of ``d`` (seeds, episodes): seeds resampled, then
    episodes within each drawn seed."""
    seed_draw, ep_draw = draws
    boot = d[seed_draw[..., None], ep_draw].mean(axis=(1, 2))
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(lo), float(hi)


def budget_loss_interval(rows: list[dict[str, Any]], episodes: dict[str, dict[str, dict[str, float]]], policy: str,
                         high: int = 100, low: int = 70, method: str = "baseline", resamples: int = 10_000,
                         seed: int = 0) -> tuple[float, float, float, int] | None:
    """(mean, lo, hi, episodes) of ``method``'s SR at ``high`` minus at ``low`` budget, paired per
    (seed, episode) (same seed, same val_unseen episode), with the two-stage bootstrap interval of
    ``episode_paired_differences``; None without runs at both budgets."""
    runs = {(int(r["budget"]), r["seed"]): episodes.get(run_key(r)) for r in rows
            if r["policy"] == policy and r["method"] == method and int(r["budget"]) in (high, low)}
    seeds = sorted({s for (_, s) in runs if runs.get((high, s)) and runs.get((low, s))})
    if not seeds:
        return None
    ids = sorted(set.intersection(*[set(runs[(high, s)]) & set(runs[(low, s)]) for s in seeds]))
    if not ids:
        return None
    d = np.array([[runs[(high, s)][e]["SR"] - runs[(low, s)][e]["SR"] for e in ids] for s in seeds])
    lo, hi = _two_stage_interval(d, _bootstrap_draws(np.random.default_rng(seed), len(seeds), len(ids), resamples))
    return float(d.mean()), lo, hi, len(ids)


def episode_paired_table(diffs: list[dict[str, Any]], metrics: Sequence[str] = PAIRED_METRICS) -> str:
    header = ["policy", "budget", "comparison", "seeds", "episodes", *[f"Δ{m} [95% CI]" for m in metrics]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for d in diffs:
        cells = [d["policy"], str(d["budget"]), f"{d['method']} − {d['baseline']}", str(d["seeds"]), str(d["episodes"])]
        for m in metrics:
            s = _scale(m)
            fmt = "{:.1f}" if s == 100 else "{:.2f}"
            cells.append(f"{fmt.format(d[m] * s)} [{fmt.format(d[m + '_lo'] * s)}, {fmt.format(d[m + '_hi'] * s)}]")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sr_loss_and_gain(rows: list[dict[str, Any]], policy: str, high: int = 100, low: int = 70,
                     method: str = "fine") -> tuple[float, float]:
    """(SR the baseline loses from ``high`` to ``low`` budget, ``method``'s SR minus the
    baseline's at ``low``), from mean SR over seeds (fractions; NaN where a row is missing)."""

    def mean_sr(m: str, b: int) -> float:
        vals = [float(r["SR"]) for r in rows if r["policy"] == policy and r["method"] == m and int(r["budget"]) == b]
        return float(np.mean(vals)) if vals else math.nan

    return mean_sr("baseline", high) - mean_sr("baseline", low), mean_sr(method, low) - mean_sr("baseline", low)


def recovery_share(rows: list[dict[str, Any]], policy: str, high: int = 100, low: int = 70, method: str = "fine") -> float:
    """Share of the baseline's SR lost from ``high`` to ``low`` budget that ``method`` recovers."""
    lost, gained = sr_loss_and_gain(rows, policy, high, low, method)
    if math.isnan(lost) or math.isnan(gained) or lost <= 0:
        return math.nan
    return gained / lost


def budget_curve(rows: list[dict[str, Any]], path: str | Path, methods: Sequence[str] = ("baseline", "fine")) -> Path:
    """SR vs budget, one line per (policy, method), error bars = 95% CI over seeds (clipped to [0, 100])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = sorted({r["policy"] for r in rows})
    fig, axes = plt.subplots(1, len(policies), figsize=(4.5 * len(policies), 3.6), squeeze=False)
    span = max(1, max(int(r["budget"]) for r in rows) - min(int(r["budget"]) for r in rows)) if rows else 1
    for ax, policy in zip(axes[0], policies):
        for k, method in enumerate(methods):
            dodge = (k - (len(methods) - 1) / 2) * 0.015 * span  # side by side, so the bars do not hide each other
            g = group_rows([r for r in rows if r["policy"] == policy and r["method"] == method], ("budget",))
            budgets = sorted(b for (b,) in g)
            if not budgets:
                continue
            stats = [t_interval([100 * float(r["SR"]) for r in g[(b,)]]) for b in budgets]
            means = [s[0] for s in stats]
            half = [0.0 if math.isnan(s[1]) else s[1] for s in stats]
            # SR lives in [0, 100]: a t-interval over 3 seeds can reach past either end, so the bars stop there
            lower = [m - max(0.0, m - h) for m, h in zip(means, half)]
            upper = [min(100.0, m + h) - m for m, h in zip(means, half)]
            ax.errorbar([b + dodge for b in budgets], means, yerr=[lower, upper], marker="o", capsize=3, label=method)
        ax.set_title(f"{policy} policy")
        ax.set_xlabel("demonstration budget (%)")
        ax.set_ylabel("SR (%) on val_unseen, 95% CI over seeds")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def claims_table(rows: list[dict[str, Any]], episodes: dict[str, dict[str, dict[str, float]]],
                 claims: Sequence[dict[str, Any]], resamples: int = 10_000) -> str:
    """One line per claim of the paper (``better`` beats ``worse``): this benchmark's paired SR
    difference better − worse per (seed, episode) with its two-stage bootstrap interval, and
    whether it agrees with the paper's sign (significantly, i.e. the interval excludes 0, or not)."""
    lines = ["| paper | comparison | budget | seeds | episodes | ΔSR here [95% CI] | sign here |", "|---|---|---|---|---|---|---|"]
    for c in claims:
        sel = [r for r in rows if ("budget" not in c or int(r["budget"]) == int(c["budget"]))
               and ("policy" not in c or r["policy"] == c["policy"])]
        diffs = episode_paired_differences(sel, episodes, method=c["better"], baseline=c["worse"], metrics=("SR",),
                                           resamples=resamples)
        where = f"{c['better']} − {c['worse']}"
        if not diffs:
            lines.append(f"| {c['paper']} | {where} | {c.get('budget', 'all')} | – | – | not run yet | – |")
            continue
        for d in diffs:
            lo, hi = d["SR_lo"], d["SR_hi"]
            if lo > 0:
                verdict = "agrees (significant)"
            elif hi < 0:
                verdict = "**disagrees (significant)**"
            else:
                verdict = "agrees, not significant" if d["SR"] > 0 else "disagrees, not significant"
            lines.append(f"| {c['paper']} | {where} | {d['budget']} | {d['seeds']} | {d['episodes']} | "
                         f"{100 * d['SR']:+.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {verdict} |")
    return "\n".join(lines)


def write_report(rows: list[dict[str, Any]], out_dir: str | Path, title: str,
                 claims: Sequence[dict[str, Any]] = ()) -> Path:
    """``report.md`` (+ ``budget_curve.png`` when there are several budgets) in ``out_dir``;
    ``claims`` (the experiment's, ``ExperimentSpec.claims``) adds the table against the paper."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    parts = [f"# {title}", "", "Mean ± 95% CI over seeds (Student t). SR, OS, SPL, nDTW in %; NE in metres.", ""]
    parts += [summary_table(rows), ""]
    if any(r.get("diagnosis") for r in rows):
        from finevln.eval.diagnose import diagnosis_table

        from finevln.eval.convergence import convergence_table

        parts += ["## Diagnosis", "", "Per run (`finevln diagnose` against the run's own evaluation; docs/diagnosis.md): "
                  "the share of evaluated episodes that ended stuck (never stopped, last >= 20 steps at one position), "
                  "actions changed and the expert action's NLL rise when the instruction comes from another frame, "
                  "actions changed by a view and by a history swap, the teacher-forced expert NLL on train / val "
                  "frames against the action marginal's, the linear grounding probe on held-out houses, shared-start "
                  "pairs told apart; \"(goal code)\": the run read an explicit code of the goal instead of its "
                  "instruction (data.instruction=goal_code).", "", diagnosis_table(rows), ""]
        curves = convergence_table(rows)
        if curves:
            parts += ["## Convergence", "", "Per kept checkpoint (train.keep_steps): teacher-forced expert NLL and "
                      "closed-loop SR / OS on the evaluation split.", "", curves]
    methods = sorted({r["method"] for r in rows} - set(BASELINE_METHODS))
    episodes = collect_episodes(rows, out / "episodes.jsonl")
    if episodes:
        write_episodes(episodes, out / "episodes.jsonl")
    has_control = any(r["method"] == "control" for r in rows)
    comparisons = [(m, "baseline") for m in [*methods, *(["control"] if has_control else [])]]
    comparisons += [(m, "control") for m in methods if has_control]  # a FINE gain beyond the tokens and l_t
    for method, against in comparisons:
        diffs = paired_differences(rows, method=method, baseline=against)
        if diffs:
            parts += [f"## Paired difference: {method} − {against} (same seed)", "",
                      "Mean ± 95% t interval over the seeds' differences:", "", paired_table(diffs), ""]
        ep = episode_paired_differences(rows, episodes, method=method, baseline=against)
        if ep:
            parts += ["Per (seed, episode) pair (same episodes and seed for both; 95% interval of a bootstrap over seeds, "
                      "then episodes):", "",
                      episode_paired_table(ep), ""]
    budgets = sorted({int(r["budget"]) for r in rows})
    if 100 in budgets and 70 in budgets:
        parts += ["## Share of the 100% → 70% SR loss recovered", ""]
        parts += ["Reported only where the baseline's 100% → 70% SR loss is significant: its 95% interval (paired per "
                  "seed and val_unseen episode, two-stage bootstrap) excludes 0.", ""]
        for policy in sorted({r["policy"] for r in rows}):
            loss = budget_loss_interval(rows, episodes, policy) if episodes else None
            significant = loss is not None and loss[1] > 0
            for method in methods:
                share = recovery_share(rows, policy, method=method)
                lost, gained = sr_loss_and_gain(rows, policy, method=method)
                if math.isnan(gained):
                    parts.append(f"- {policy}, {method}: n/a (no {method} or baseline row at 70%)")
                    continue
                if loss is None:
                    txt = "n/a (no per-episode outcomes of the baseline at both budgets)"
                elif not significant:
                    what = "a significant gain" if loss[2] < 0 else "not significant"
                    txt = (f"not reported: the baseline's loss {100 * loss[0]:.1f} SR points [{100 * loss[1]:.1f}, "
                           f"{100 * loss[2]:.1f}] is {what}")
                else:
                    txt = "n/a (baseline lost no SR)" if math.isnan(share) else f"{100 * share:.0f}%"
                    txt += f" (the baseline lost {100 * loss[0]:.1f} SR points [{100 * loss[1]:.1f}, {100 * loss[2]:.1f}])"
                parts.append(f"- {policy}, {method}: {txt}; {method} at 70% is {100 * gained:+.1f} points from the "
                             f"baseline (mean SR over seeds; the baseline lost {100 * lost:.1f} from 100% to 70%)")
        parts.append("")
    if claims:
        parts += ["## Against the paper", "",
                  "Each row: a comparison the paper reports a sign for, and this benchmark's paired SR difference.", "",
                  claims_table(rows, episodes, claims), ""]
    if len(budgets) > 1:
        drawn = tuple(m for m in (*BASELINE_METHODS, *methods) if any(r["method"] == m for r in rows))
        budget_curve(rows, out / "budget_curve.png", methods=drawn)  # every method of the table
        parts += ["![SR vs budget](budget_curve.png)", ""]
    from finevln.core.io import atomic_write_text

    atomic_write_text(out / "report.md", "\n".join(parts))
    return out / "report.md"
