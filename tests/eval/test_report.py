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
