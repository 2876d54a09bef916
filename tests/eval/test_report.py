import math

import pytest

from finevln.eval.report import paired_differences, recovery_share, summary_table, t_interval, write_report


def _row(policy, budget, method, seed, sr, spl=None):
    return {"policy": policy, "budget": budget, "method": method, "seed": seed, "episodes": 10,
            "NE": 1.0, "OS": sr, "SR": sr, "SPL": spl if spl is not None else sr, "nDTW": 0.5}


def test_t_interval_matches_hand_value():
    mean, half = t_interval([1.0, 2.0, 3.0])
    # sd = 1, sem = 1/sqrt(3), t(0.975, 2) = 4.302653
    assert mean == pytest.approx(2.0)
    assert half == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)
    assert math.isnan(t_interval([1.0])[1])


def test_paired_difference_pairs_by_seed():
    rows = [_row("discrete", 70, "baseline", s, 0.2 + 0.1 * s) for s in range(3)]
    rows += [_row("discrete", 70, "fine", s, 0.3 + 0.1 * s) for s in range(3)]
    rows.append(_row("discrete", 70, "fine", 9, 0.9))  # unpaired seed: ignored
    (d,) = paired_differences(rows)
    assert d["seeds"] == 3
    assert d["SR"] == pytest.approx(0.1)
    assert d["SR_ci95"] == pytest.approx(0.0, abs=1e-9)


def test_recovery_share_is_the_papers_fraction():
    rows = [_row("c", 100, "baseline", 0, 0.582), _row("c", 70, "baseline", 0, 0.385), _row("c", 70, "fine", 0, 0.453)]
    assert recovery_share(rows, "c") == pytest.approx(0.068 / 0.197)
    # no loss from 100 to 70: undefined, not a division by zero
    rows2 = [_row("c", 100, "baseline", 0, 0.3), _row("c", 70, "baseline", 0, 0.3), _row("c", 70, "fine", 0, 0.4)]
    assert math.isnan(recovery_share(rows2, "c"))


def test_write_report(tmp_path):
    rows = [_row("discrete", b, m, s, 0.1 * s + (0.1 if m == "fine" else 0) + b / 1000)
            for b in (100, 70, 30) for m in ("baseline", "fine") for s in range(3)]
    path = write_report(rows, tmp_path, "budgets")
    text = path.read_text()
    assert "| discrete | 100 | baseline | 3 | 30 |" in text
    assert "fine − baseline" in text and "recovered" in text
    assert (tmp_path / "budget_curve.png").stat().st_size > 1000
    assert summary_table(rows).count("\n") == 2 + 6 - 1


def test_episode_level_paired_difference_and_its_cache(tmp_path):
    import json

    from finevln.eval.report import collect_episodes, episode_paired_differences, run_key, write_episodes

    rows, episodes = [], {}
    for seed in (0, 1):
        for method, sr in (("baseline", [1, 0, 0, 0]), ("fine", [1, 1, 0, 1 - seed])):
            run_dir = tmp_path / f"{method}{seed}" / "eval_val_unseen"
            run_dir.mkdir(parents=True)
            other = tmp_path / f"{method}{seed}" / "eval_val_unseen_detector"  # another evaluation: never read
            other.mkdir()
            (other / "episodes.rank0.jsonl").write_text(json.dumps(
                {"episode_id": "e0", "SR": 0.5, "SPL": 0.5, "NE": 9.0, "OS": 0.5, "nDTW": 0.5}) + "\n")
            lines = [json.dumps({"episode_id": f"e{i}", "SR": v, "SPL": v / 2, "NE": 3.0 - v, "OS": v, "nDTW": 0.5})
                     for i, v in enumerate(sr)]
            (run_dir / "episodes.rank0.jsonl").write_text("\n".join(lines) + "\n{\"torn")
            rows.append({**_row("discrete", 70, method, seed, sum(sr) / 4), "row": f"d70_{method}",
                         "run_dir": str(run_dir.parent)})
    episodes = collect_episodes(rows)
    assert episodes[run_key(rows[0])]["e1"]["SR"] == 0.0 and len(episodes) == 4
    (d,) = episode_paired_differences(rows, episodes, resamples=2000)
    # differences per (seed, episode): seed 0 (0, 1, 0, 1), seed 1 (0, 1, 0, 0) -> mean 0.375
    assert (d["seeds"], d["episodes"]) == (2, 4)
    assert d["SR"] == pytest.approx(0.375)
    assert d["NE"] == pytest.approx(-0.375)
    assert 0.0 <= d["SR_lo"] <= d["SR"] <= d["SR_hi"] <= 0.75
    # the committed cache gives the same answer once the runs are gone
    write_episodes(episodes, tmp_path / "episodes.jsonl")
    gone = [{**r, "run_dir": str(tmp_path / "missing")} for r in rows]
    again = episode_paired_differences(gone, collect_episodes(gone, tmp_path / "episodes.jsonl"), resamples=2000)
    assert again == [d]
    text = write_report(rows, tmp_path / "report", "t").read_text()
    assert "bootstrap" in text and "37.5 [" in text
