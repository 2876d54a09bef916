"""scripts/paired_evals.py: two evaluations compared episode by episode, with a seeded interval."""

import json

from script_helpers import load_script


def _eval_dir(path, sr_by_episode):
    path.mkdir()
    with open(path / "episodes.rank0.jsonl", "w") as f:
        for i, sr in enumerate(sr_by_episode):
            still = [[0.0, 0.0]] * 31  # 30 steps without moving: stuck, pressing FORWARD
            f.write(json.dumps({"episode_id": f"e{i}", "SR": sr, "OS": sr, "called_stop": bool(sr),
                                "trajectory": [[0.0, 0.0]] if sr else still,
                                "actions": [0] if sr else [1] * 30}) + "\n")
    return str(path)


def test_b_minus_a_over_shared_episodes_with_a_reproducible_interval(tmp_path, capsys):
    mod = load_script("scripts/paired_evals.py")
    a = _eval_dir(tmp_path / "a", [0, 0, 1, 0])
    b = _eval_dir(tmp_path / "b", [1, 0, 1, 1])
    out = mod.compare(a, b, resamples=500)
    assert out["episodes"] == 4 and out["SR"]["A"] == 25.0 and out["SR"]["B_minus_A"] == 50.0
    lo, hi = out["SR"]["interval"]
    assert 0.0 <= lo <= 50.0 <= hi <= 100.0 and mod.compare(a, b, resamples=500) == out  # seeded
    assert out["stuck"]["A"]["forward_blocked"] == 3 and out["stuck"]["B"]["episodes"] == 1
    assert mod.main([a, b]) == 0 and "SR: A 25.0  B 75.0  B - A +50.0" in capsys.readouterr().out
