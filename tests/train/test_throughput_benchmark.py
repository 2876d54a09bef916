"""benchmarks/train_throughput.py on a real prepared store (the tiny preset): it times the step
``finevln train`` runs, with the grounding co-training where the config has it (the bank read
from the store's data root) and again without it, and reports both ratios (a smoke run of one
step each; the numbers themselves are not asserted)."""

import json

import pytest
from script_helpers import load_script

pytestmark = pytest.mark.sim


def test_cotraining_path_on_a_real_store(tiny_pipeline, capsys):
    from finevln.cli.demo import TINY_OVERRIDES

    module = load_script("benchmarks/train_throughput.py")
    assert module.main(["--store", str(tiny_pipeline / "prepared"), "--steps", "1", "--warmup", "0",
                        "--threads", "1", "--batch-size", "4", "--policies", "discrete",
                        *[f"--set={o}" for o in TINY_OVERRIDES]]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    result = json.loads(out[-1])
    rows = {(r["method"], r["cotrain"]): r for r in result["rows"]}
    assert set(rows) == {("baseline", True), ("fine", True), ("baseline", False), ("fine", False)}
    assert all(r["source"].startswith("prepared store") and r["step_ms"] > 0 for r in rows.values())
    assert rows[("fine", True)]["fine_tokens"] == 4 and rows[("baseline", True)]["fine_tokens"] == 0  # S = 3 (+1)
    # the tiny overrides reached the worker processes: a 32-wide policy, not the embedded default
    assert rows[("baseline", True)]["trainable_params"] < 2e6
    # FINE's gradient-norm steps (every train.grad_norm_every) are timed and amortised
    assert rows[("fine", True)]["gradient_norm_step_ms"] > 0
    # the headline is FINE's own cost (both steps without the co-training they share), the
    # config's step with the co-training a second figure
    ratio = result["fine_over_baseline"]["discrete"]
    assert set(ratio) == {"throughput", "throughput_with_cotrain", "peak_memory"}
    assert ratio["throughput"] == pytest.approx(rows[("fine", False)]["samples_per_s"]
                                                / rows[("baseline", False)]["samples_per_s"])
    assert ratio["throughput_with_cotrain"] == pytest.approx(rows[("fine", True)]["samples_per_s"]
                                                             / rows[("baseline", True)]["samples_per_s"])
    assert (tiny_pipeline / "grounding_bank").is_dir()  # co-training read (or built) the data root's bank
