"""Two evaluations of the same episodes, compared episode by episode (one seed, the lab notes' reading).

``B - A`` for SR, OS (and any other per-episode metric named with ``--metrics``) over the episodes both
evaluated, with a 95% bootstrap interval over episodes (10,000 resamples, seeded: the same numbers on
every run; ``finevln report``'s two-stage bootstrap with one seed); plus, from each episode's recorded positions, how many episodes of each ended stuck
(``finevln.eval.diagnose.stuck_episodes``). The tables' readings use the two-stage (seed, episode)
bootstrap of ``finevln report`` over several seeds; this is for one-seed pilots.

    python scripts/paired_evals.py RUN_A/eval_val_seen RUN_B/eval_val_seen
    python scripts/paired_evals.py A B --json          # one JSON line
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def compare(a_dir: str, b_dir: str, metrics: tuple[str, ...] = ("SR", "OS"), resamples: int = 10_000,
            seed: int = 0) -> dict:
    from finevln.eval.diagnose import stuck_episodes
    from finevln.eval.evaluator import load_results
    from finevln.eval.report import _bootstrap_draws, _two_stage_interval

    a = {r["episode_id"]: r for r in load_results(a_dir)}
    b = {r["episode_id"]: r for r in load_results(b_dir)}
    ids = sorted(set(a) & set(b))
    if not ids:
        raise SystemExit(f"paired_evals: {a_dir} and {b_dir} share no episode")
    draws = _bootstrap_draws(np.random.default_rng(seed), 1, len(ids), resamples)  # one seed: episodes resampled
    out = {"episodes": len(ids), "A": a_dir, "B": b_dir}
    for m in metrics:
        va = np.array([float(a[i][m]) for i in ids])
        vb = np.array([float(b[i][m]) for i in ids])
        d = vb - va
        lo, hi = _two_stage_interval(d[None, :], draws)
        scale = 100.0 if m in ("SR", "OS", "SPL", "nDTW", "sDTW") else 1.0
        out[m] = {"A": scale * va.mean(), "B": scale * vb.mean(), "B_minus_A": scale * d.mean(),
                  "interval": [scale * lo, scale * hi]}
    out["stuck"] = {"A": stuck_episodes([a[i] for i in ids]), "B": stuck_episodes([b[i] for i in ids])}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", help="evaluation folder A (finevln eval's output)")
    p.add_argument("b", help="evaluation folder B, the same episodes")
    p.add_argument("--metrics", default="SR,OS", help="comma-separated per-episode metrics (default SR,OS)")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    args = p.parse_args(argv)
    out = compare(args.a, args.b, tuple(m for m in args.metrics.split(",") if m))
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['episodes']} episodes; B - A with a 95% bootstrap interval over episodes")
    for m in args.metrics.split(","):
        r = out[m]
        print(f"{m}: A {r['A']:.1f}  B {r['B']:.1f}  B - A {r['B_minus_A']:+.1f} [{r['interval'][0]:+.1f}, {r['interval'][1]:+.1f}]")
    for side in ("A", "B"):
        s = out["stuck"][side]
        print(f"stuck ({side}): {s['episodes']} episodes ({s['forward_blocked']} FORWARD into a wall, {s['turning']} "
              f"turning, {s['unknown']} without actions), median still steps {s['median_final_still_steps']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
