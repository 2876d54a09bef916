"""benchmarks/serve_latency.py from nothing (the tiny preset): it builds and exports a FINE policy
that reads detector boxes, sends the simulator's boxes with each frame (no 422
boxes_required), batches the concurrent sessions, and ends in one JSON line (numbers not asserted)."""

import json

from script_helpers import load_script


def test_builds_its_policy_and_serves_boxes_without_errors(tmp_path, capsys):
    module = load_script("benchmarks/serve_latency.py")
    assert module.main(["--preset", "tiny", "--work", str(tmp_path), "--steps", "3", "--load-sessions", "2",
                        "--load-steps", "3", "--batch-window-ms", "50"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["boxes_sent"] is True  # FINE's default: l_t from the simulator's boxes
    assert result["errors"] == 0 and result["load_errors"] == 0 and result["load_steps"] == 6
    assert result["e2e_ms_p50_1"] > 0 and result["e2e_ms_p50_4_unbatched"] > 0 and result["mean_batch_4"] >= 1
    assert (tmp_path / "export" / "manifest.json").exists()
