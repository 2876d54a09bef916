"""The train/test gap of FINE's location token l_t, measured on an experiment's FINE runs.

FINE feeds l_t with Grounding DINO (here: simulator) boxes at training time; the paper discards
the detector at test time, so by default the agent feeds the learned no-box token. This script
evaluates every FINE run of ``results/<experiment>/summary.json`` a second time with the
detector kept at test time (``finevln eval RUN --detector-at-inference``; resumable, skipped
when done) and writes ``results/<experiment>/detector_gap.md``: SR / NE per budget, default
vs with the detector, mean over seeds, next to the baseline.

    python scripts/detector_gap.py budget_table --jobs 2
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment")
    ap.add_argument("--results", default="results")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--jobs", type=int, default=1, help="evaluations side by side (one worker each)")
    args = ap.parse_args()
    summary_path = Path(args.results) / args.experiment / "summary.json"
    rows = json.loads(summary_path.read_text())
    fine = [r for r in rows if r["method"] == "fine"]
    if not fine:
        print(f"{summary_path}: no FINE rows", file=sys.stderr)
        return 2

    def run(r: dict) -> dict:
        out = Path(r["run_dir"]) / f"eval_{args.split}_detector"
        if not (out / "metrics.json").is_file() or json.loads((out / "metrics.json").read_text())["episodes"] < r["episodes"]:
            subprocess.run([sys.executable, "-m", "finevln", "eval", r["run_dir"], "--split", args.split,
                            "--detector-at-inference", "--workers", "1", "--no-progress",
                            "--limit", str(r["episodes"])], check=True, stdout=subprocess.DEVNULL)
        return {**r, "detector": json.loads((out / "metrics.json").read_text())}

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        done = list(pool.map(run, fine))
    by = defaultdict(lambda: defaultdict(list))
    for r in done:
        key = (r["policy"], int(r["budget"]))
        by[key]["fine_SR"].append(100 * r["SR"])
        by[key]["det_SR"].append(100 * r["detector"]["SR"])
        by[key]["fine_NE"].append(r["NE"])
        by[key]["det_NE"].append(r["detector"]["NE"])
    for r in rows:
        if r["method"] == "baseline" and (r["policy"], int(r["budget"])) in by:
            by[(r["policy"], int(r["budget"]))]["base_SR"].append(100 * r["SR"])
            by[(r["policy"], int(r["budget"]))]["base_NE"].append(r["NE"])
    mean = lambda v: sum(v) / len(v) if v else float("nan")  # noqa: E731
    lines = [f"# FINE's location token at test time ({args.experiment}, {args.split})", "",
             "Mean over seeds. `FINE` = the paper's inference (no detector, l_t = the learned no-box token); "
             "`FINE + detector` = the same checkpoints with simulator detections of the parsed landmarks fed to l_t "
             "(`finevln eval RUN --detector-at-inference`).", "",
             "| policy | budget | seeds | baseline SR | FINE SR | FINE + detector SR | baseline NE | FINE NE | FINE + detector NE |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (policy, budget), v in sorted(by.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        lines.append(f"| {policy} | {budget} | {len(v['fine_SR'])} | {mean(v['base_SR']):.1f} | {mean(v['fine_SR']):.1f} | "
                     f"{mean(v['det_SR']):.1f} | {mean(v['base_NE']):.2f} | {mean(v['fine_NE']):.2f} | {mean(v['det_NE']):.2f} |")
    out = summary_path.parent / "detector_gap.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nwritten: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
