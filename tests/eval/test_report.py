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


def _runs_with_episodes(tmp_path, outcomes):
    """rows + episode files: outcomes {(budget, method): [per-episode SR list] for every seed}."""
    import json

    rows = []
    for (budget, method), sr in outcomes.items():
        for seed in range(3):
            run = tmp_path / f"{method}{budget}_{seed}"
            (run / "eval_val_unseen").mkdir(parents=True)
            (run / "eval_val_unseen" / "episodes.rank0.jsonl").write_text("".join(
                json.dumps({"episode_id": f"e{i}", "SR": v, "SPL": v, "NE": 1.0, "OS": v, "nDTW": 0.5}) + "\n"
                for i, v in enumerate(sr)))
            rows.append({**_row("discrete", budget, method, seed, sum(sr) / len(sr)), "row": f"d{budget}_{method}",
                         "run_dir": str(run)})
    return rows


def test_recovery_share_only_where_the_budget_loss_is_significant(tmp_path):
    from finevln.eval.report import budget_loss_interval, collect_episodes

    big = _runs_with_episodes(tmp_path / "a", {(100, "baseline"): [1] * 16 + [0] * 4, (70, "baseline"): [1] * 4 + [0] * 16,
                                               (70, "fine"): [1] * 10 + [0] * 10, (70, "control"): [1] * 6 + [0] * 14})
    mean, lo, hi, n = budget_loss_interval(big, collect_episodes(big), "discrete", resamples=2000)
    assert (mean, n) == (pytest.approx(0.6), 20) and 0 < lo < mean < hi
    text = write_report(big, tmp_path / "ra", "t").read_text()
    assert "- discrete, fine: 50%" in text  # (0.5 - 0.2) / (0.8 - 0.2)
    assert "fine − control" in text and "control − baseline" in text  # FINE against the capacity-matched control too
    none = _runs_with_episodes(tmp_path / "b", {(100, "baseline"): [1, 0] * 10, (70, "baseline"): [0, 1] * 9 + [1, 1],
                                                (70, "fine"): [1] * 20})
    text = write_report(none, tmp_path / "rb", "t").read_text()
    assert "- discrete, fine: not reported" in text and "is not significant" in text


def test_claims_table_puts_this_benchmarks_sign_next_to_the_papers(tmp_path):
    from finevln.eval.report import claims_table, collect_episodes

    rows = _runs_with_episodes(tmp_path, {(70, "baseline"): [1] * 4 + [0] * 16, (70, "fine"): [1] * 14 + [0] * 6,
                                          (70, "placebo"): [1] * 5 + [0] * 15})
    claims = [{"better": "fine", "worse": "baseline", "paper": "FINE helps"},
              {"better": "baseline", "worse": "placebo", "paper": "the placebo hurts"},
              {"better": "fine", "worse": "explicit", "paper": "full beats explicit"}]
    text = claims_table(rows, collect_episodes(rows), claims, resamples=2000)
    lines = text.splitlines()
    assert "agrees (significant)" in lines[2] and "+50.0" in lines[2]
    assert "disagrees, not significant" in lines[3] and "-5.0" in lines[3]
    assert "not run yet" in lines[4]
    report = write_report(rows, tmp_path / "r", "t", claims=claims).read_text()
    assert "## Against the paper" in report and "the placebo hurts" in report


def test_cli_report_uses_an_experiments_claims_only_for_results_of_that_name(tmp_path, capsys):
    import argparse
    import json

    from finevln.cli import report as cli

    rows = [_row("discrete", 70, m, s, 0.2) for m in ("baseline", "fine") for s in range(2)]
    for folder in (tmp_path / "results" / "design_choices", tmp_path / "results" / "superseded" / "design_choices"):
        folder.mkdir(parents=True)
        (folder / "summary.json").write_text(json.dumps(rows))
        assert cli.run(argparse.Namespace(results=[str(folder)], title=None)) == 0
    current = (tmp_path / "results" / "design_choices" / "report.md").read_text()
    old = (tmp_path / "results" / "superseded" / "design_choices" / "report.md").read_text()
    assert "## Against the paper" in current and "S = 10 beats S = 2" in current
    assert "## Against the paper" not in old and old.startswith("# design_choices")


def test_diagnosed_rows_get_the_diagnosis_table_the_recipe_search_had(tmp_path):
    from finevln.eval.diagnose import diagnosis_table

    rows = [{**_row("discrete", 100, "pre_co", 0, 0.15), "row": "pre_co_D100", "recipe": "pretraining + co-training",
             "train_steps": 926, "train_seconds": 1320.0,
             "diagnosis": {"changed_under_swap": 0.0624, "nll_rise": -0.0057, "teacher_forced_accuracy": 0.62,
                           "probe_exist": 0.7467, "probe_where": None, "probe_direction": 0.4133,
                           "pairs_told_apart": None}},
            {**_row("discrete", 100, "floor", 0, 0.2), "row": "floor_D100"},  # not diagnosed: no line
            {**_row("discrete", 100, "goal", 0, 0.3), "row": "goal_code_D100", "recipe": "floor", "train_steps": 926,
             "train_seconds": 600.0,
             "diagnosis": {"changed_under_swap": 0.25, "nll_rise": 0.1, "teacher_forced_accuracy": 0.7,
                           "changed_under_view_swap": 0.5, "changed_under_history_swap": 0.125, "train_nll": 0.7,
                           "val_nll": 0.8, "marginal_nll": 1.02, "instruction": "goal_code", "stuck": 0.44,
                           "convergence": [{"step": 100, "train_nll": 0.9, "val_nll": 0.95, "val_marginal_nll": 1.02,
                                            "val_accuracy": 0.6, "SR": 0.1, "OS": 0.2, "episodes": 100}]}}]
    table = diagnosis_table(rows)
    # a row diagnosed before the view / history, NLL and stuck columns existed shows "-" there
    assert table.splitlines()[2] == ("| pre_co_D100 | pretraining + co-training | D100 | 926 | 15.0 | 1.00 | 15.0 | - | 6.2% | "
                                     "-0.0057 | - / - | - | 0.75 / - / 0.41 | - | 22 |")
    assert table.splitlines()[3] == ("| goal_code_D100 | floor (goal code) | D100 | 926 | 30.0 | 1.00 | 30.0 | 44.0% | 25.0% | "
                                     "+0.1000 | 50.0% / 12.5% | 0.700 / 0.800 (1.020) | - / - / - | - | 10 |")
    assert len(table.splitlines()) == 4
    report = write_report(rows, tmp_path, "recipes").read_text()
    assert "## Diagnosis" in report and "## Convergence" in report and "| 100 | 0.900 | 0.950 | 1.020 | 60.0 | 10.0 | 20.0 | 100 |" in report
    assert "## Diagnosis" not in write_report(rows[1:2], tmp_path, "recipes").read_text()
