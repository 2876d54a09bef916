"""The inference-overhead benchmark script still runs and ends in one JSON line (a smoke
run with two repetitions; the numbers themselves are not asserted)."""

import json

import pytest
from script_helpers import load_script


@pytest.mark.slow
def test_benchmark_smoke(capsys):
    pytest.importorskip("transformers")
    module = load_script("benchmarks/inference_overhead.py")
    assert module.main(["--reps", "2", "--warmup", "0", "--context", "16", "--layer-reps", "1",
                        "--layer-context", "32", "--navila-layer-reps", "1", "--navila-layer-context", "32"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("## FINE inference overhead")
    result = json.loads(lines[-1])
    assert result["embedded"]["fine_tokens"] == 11
    assert result["embedded"]["fine_inference_total"] < result["embedded"]["fine_training_total"]
    assert 8.0e9 < result["qwen2_5_vl_7b_sized"]["vlm_params"] < 8.6e9  # Qwen2.5-VL-7B is 8.29B
    layer = result["qwen2_5_vl_7b_layer_scaled"]
    assert layer["context_tokens"] == 32 and layer["fine_tokens"] == 11 and layer["latency_ratio"] > 0
    assert layer["oae_width"] == 512 and layer["latency_ratio_full_width"] > 0  # the 7B configs' FINE
    # the median of per-pair ratios of interleaved layer calls, with its spread
    spread = layer["latency_ratio_spread"]
    assert spread["pairs"] == 1 and spread["min"] <= layer["latency_ratio"] <= spread["max"]
    assert layer["clock"] == "process user CPU time"
    # the FLOP-equivalent: 11 tokens over 32 of context through the dense masked layer
    assert layer["latency_ratio_flop_equivalent"] > 43 / 32
    assert layer["fine_inference_params"] < layer["fine_inference_params_full_width"]
    assert "share" in result["qwen2_5_vl_7b_sized"]["rows"][0]
    # NaVILA: one Llama-3-8B-width layer the same way, and FINE's share of the 8.49B model
    navila = result["navila_8b_layer_scaled"]
    assert navila["layers"] == 32 and navila["context_tokens"] == 32 and navila["fine_tokens"] == 11
    assert navila["oae_width"] == 512 and navila["latency_ratio"] > 0 and navila["latency_ratio_spread"]["pairs"] == 1
    sized = result["navila_8b_sized"]
    assert 8.4e9 < sized["vlm_params"] < 8.6e9 and 8.0e9 < sized["llm_params"] < 8.1e9  # Llama-3-8B is 8.03B
    assert sized["config"] == "experiments/navila_8b/text_fine.yaml"
    assert sized["share"] <= result["paper"]["share_of_8b"]
    assert sized["inference_total"] == navila["fine_inference_params"]


def test_only_sized_counts_fine_at_7b_width_with_bottlenecks(capsys):
    """``--only sized``: the parameter counts at H = 3584 alone (meta device, no timing). Row 0
    is FINE as the 7B experiment configs set it (OAE / QPool at width 512: under the paper's 1.7%
    of the 8.29B model); the OAE / QPool bottleneck widths bring the share under 1%, full width
    is 3-5%."""
    pytest.importorskip("transformers")
    module = load_script("benchmarks/inference_overhead.py")
    assert module.main(["--only", "sized"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = result["qwen2_5_vl_7b_sized"]["rows"]
    assert rows[0]["config"] == "experiments/qwen2_5_vl_7b/dualvln_fine.yaml"
    assert (rows[0]["mlp_ratio"], rows[0]["width"], rows[0]["qpool_width"]) == (4.0, 512, 512)
    assert rows[0]["share"] <= result["paper"]["share_of_8b"]
    full = [r for r in rows if (r["mlp_ratio"], r["width"]) == (4.0, 3584)]
    assert len(full) == 1 and 0.03 < full[0]["share"] < 0.05
    assert len({(r["mlp_ratio"], r["width"]) for r in rows}) == len(rows)  # the configured row is not repeated
    narrow = [r for r in rows if r["width"] < 3584]
    assert {r["width"] for r in narrow} == {512, 256}
    assert all(r["share"] < 0.01 and r["sgad"] == rows[0]["sgad"] for r in narrow)


def test_only_navila_runs_the_navila_rows_alone(capsys):
    """``--only navila``: the NaVILA rows (d) alone, here at a 32-token context: the Llama-3-8B-width
    layer and FINE's share of the 8.49B model (under the paper's 1.7%)."""
    pytest.importorskip("transformers")
    module = load_script("benchmarks/inference_overhead.py")
    assert module.main(["--only", "navila", "--navila-layer-reps", "1", "--navila-layer-context", "32"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    result = json.loads(out[-1])
    assert result["only"] == "navila" and result["navila_8b_layer_scaled"]["layers"] == 32
    assert result["navila_8b_sized"]["share"] <= result["paper"]["share_of_8b"]
    assert any(line.startswith("| (d) NaVILA: FINE inference params") for line in out)
