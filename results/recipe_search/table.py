"""The recipe-search table from runs/recipe_search/: val_seen metrics, the instruction-swap
reliance and the grounding probe of scripts/diagnose_policy.py, and each run's wall time.

    python results/recipe_search/table.py [RUNS_DIR]   # prints Markdown, writes summary.json

A run that is no longer on this machine keeps its row from the committed summary.json.
"""

import json
import sys
from pathlib import Path

RUNS = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/recipe_search")
HERE = Path(__file__).parent
ORDER = ["floor_D100", "ctx_D100", "pre_co_D100", "floor_e2_D100", "pre_co_e2_D100", "pre_co_e2_D30", "pre_co_i10_D100", "pre_co_ss2_D100", "pre_co_ss2_fine_D100", "pre_co_ew_D100"]
RECIPE = {
    "floor": "no pretraining (the previous default)",
    "ctx": "no pretraining, frozen MiniLM contextual instruction states",
    "pre_co": "grounding pretraining + co-training (0.5 x QA, 32 questions a step)",
    "pre_co_i10": "as pre_co, the LM initialised with std 0.1 (pretraining and all)",
    "pre_co_ss2": "as pre_co, the training episodes in counterfactual pairs (shared_start=2)",
    "pre_co_ss2_fine": "**FINE** (not the baseline) on pre_co_ss2's recipe and data",
    "pre_co_ew": "as pre_co, pretraining and co-training on exist + where only (its own pretraining)",
}


def row(name: str) -> dict | None:
    run = RUNS / name
    diag, metrics = RUNS / f"{name}_diagnose.md", RUNS / f"{name}_eval_val_seen" / "metrics.json"
    if not diag.is_file() or not metrics.is_file():
        return None
    d = json.loads(diag.read_text().strip().splitlines()[-1])
    m = json.loads(metrics.read_text())
    rel = d["input_reliance"]
    info = json.loads((run / "run.json").read_text())
    seconds = (run / "checkpoints" / "latest.json").stat().st_mtime - (run / "run.json").stat().st_mtime
    probe = d.get("grounding_probe", {})
    return {"run": name, "recipe": RECIPE[name.rsplit("_", 1)[0].removesuffix("_e2")],
            "budget": name.rsplit("_", 1)[1], "updates": info["total_steps"], "SR": 100 * m["SR"], "NE": m["NE"],
            "OS": 100 * m["OS"], "episodes": m["episodes"],
            "changed_under_swap": 100 * (1 - rel["instruction swapped"]["agreement"]),
            "nll_rise": rel["instruction swapped"]["nll"] - rel["as given"]["nll"],
            "teacher_forced_accuracy": 100 * rel["as given"]["accuracy"],
            "probe_exist": probe.get("exist", {}).get("probe_accuracy"), "probe_direction": probe.get("direction", {}).get("probe_accuracy"),
            "probe_where": probe.get("where", {}).get("probe_accuracy"),
            "pairs_told_apart": d.get("shared_start_divergence", {}).get("groups_policy_differs"),
            "train_minutes": seconds / 60}


committed = {r["run"]: r for r in json.loads((HERE / "summary.json").read_text())} if (HERE / "summary.json").is_file() else {}
rows = [r for r in (row(n) or committed.get(n) for n in ORDER) if r]
print("| run | recipe | budget | updates | SR | NE | OS | actions changed by an instruction swap | NLL rise | probe exist / where / direction | pairs told apart | train min |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    pairs = f"{100 * r['pairs_told_apart']:.1f}%" if r.get("pairs_told_apart") is not None else "-"
    probe = " / ".join(f"{r[k]:.2f}" if r.get(k) is not None else "-" for k in ("probe_exist", "probe_where", "probe_direction"))
    print(f"| {r['run']} | {r['recipe']} | {r['budget']} | {r['updates']} | {r['SR']:.1f} | {r['NE']:.2f} | {r['OS']:.1f} | "
          f"{r['changed_under_swap']:.1f}% | {r['nll_rise']:+.4f} | {probe} | {pairs} | {r['train_minutes']:.0f} |")
(HERE / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
