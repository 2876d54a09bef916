"""Evaluation throughput: episodes per minute with 1 and with 2 worker processes, measured side
by side in one run on the same episodes, and the ratio.

    python benchmarks/eval_throughput.py                                  # expert agent, tiny data made here
    python benchmarks/eval_throughput.py --data data/embedded --checkpoint outputs/demo/runs/FINE --episodes 8

Prints a Markdown table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="data root (default: a tiny benchmark generated in a temporary folder)")
    ap.add_argument("--checkpoint", help="trained run to evaluate (default: the recorded expert)")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--episodes", type=int, default=8)
    args = ap.parse_args(argv)

    from finevln.eval.evaluator import AgentSpec, evaluate

    tmp = Path(tempfile.mkdtemp(prefix="finevln-evalbench-"))
    try:
        data = args.data
        if data is None:
            from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset

            data = tmp / "data"
            generate_dataset(data, GenerateConfig.tiny(width=96, height=96, val_unseen_houses=2,
                                                       val_unseen_episodes_per_house=max(1, args.episodes // 2)),
                             progress=False)
        spec = AgentSpec("checkpoint", args.checkpoint) if args.checkpoint else AgentSpec("expert")
        rows = {}
        for workers in (1, 2):
            start = time.perf_counter()
            m = evaluate(data, args.split, tmp / f"w{workers}", spec, workers=workers, limit=args.episodes, progress=False)
            seconds = time.perf_counter() - start
            rows[workers] = {"episodes": m["episodes"], "seconds": round(seconds, 2),
                             "episodes_per_min": round(60 * m["episodes"] / seconds, 2), "SR": m["SR"]}
        ratio = rows[2]["episodes_per_min"] / rows[1]["episodes_per_min"]
        print(f"| workers | episodes | seconds | episodes/min | SR |\n|---|---|---|---|---|")
        for w, r in rows.items():
            print(f"| {w} | {r['episodes']} | {r['seconds']} | {r['episodes_per_min']} | {r['SR']:.2f} |")
        print(f"\nratio 2 workers / 1 worker: {ratio:.2f} (agent: {spec.kind}; includes worker start-up)")
        print(json.dumps({"benchmark": "eval_throughput", "agent": spec.kind, "workers_1": rows[1], "workers_2": rows[2],
                          "ratio_2_over_1": round(ratio, 3)}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
