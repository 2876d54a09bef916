"""Experiment specs: every committed row loads (the paper's tables and the pilots that replaced
the results/*/run.sh scripts), shared rows share one run, bad names are clear."""

from dataclasses import replace
from pathlib import Path

import pytest

from finevln.core.config import ConfigError, load_yaml
from finevln.runner.reproduce import known_experiments, load_row, load_spec

ROOT = Path(__file__).resolve().parents[2] / "experiments"
# single-seed, val_seen-only experiments (lab notes in results/<name>/README.md); their methods
# name recipes, not the paper's baseline / fine / control
PILOTS = {"pilot_faithful_fine", "protocol_pilot", "recipe_search", "convergence", "dagger_pilot",
          "dagger_recipe"}


def test_every_committed_row_loads_with_its_method():
    names = known_experiments(ROOT)
    assert {"budget_table", "branch_ablation", "design_choices"} <= set(names) and PILOTS <= set(names)
    for name in sorted(set(names) - PILOTS):
        spec = load_spec(name, ROOT)
        assert len(spec.seeds) >= 3
        for path in spec.rows:
            row, cfg = load_row(path, [], 0, Path("runs"))
            assert cfg.data.budget == f"D{row['budget']}"
            # the row's method is the config's, but for rows named after an ablation of FINE
            assert cfg.fine.method == (row["method"] if row["method"] in ("baseline", "control") else
                                       "placebo" if row["method"] == "placebo" else "fine"), path
            if row["method"] == "control":
                assert cfg.fine.attached and not cfg.fine.trains_aux


def test_pilots_are_experiments_evaluated_on_val_seen_and_diagnosed():
    for name in PILOTS:
        spec = load_spec(name, ROOT)
        assert spec.seeds == (0,) and spec.eval_split == "val_seen"
        for path in spec.rows:
            row, cfg = load_row(path, [], 0, Path("runs"))
            assert cfg.data.budget == f"D{row['budget']}", path
    assert load_spec("recipe_search", ROOT).diagnose == {"samples": 1000, "probe": True}
    row, cfg = load_row(ROOT / "recipe_search" / "pre_co_ss2_D100.yaml", [], 0, Path("runs"))
    assert row["diagnose"] == {"pairs": True} and cfg.data.root == "data/shared2"
    # the convergence curve (10x the updates, checkpoints kept) and the goal-code control
    row, cfg = load_row(ROOT / "convergence" / "baseline_10x_D100.yaml", [], 0, Path("runs"))
    assert row["diagnose"] == {"convergence": True} and cfg.train.keep_steps[-1] == cfg.train.steps == 9260
    _, goal = load_row(ROOT / "convergence" / "goal_code_D100.yaml", [], 0, Path("runs"))
    _, plain = load_row(ROOT / "convergence" / "baseline_D100.yaml", [], 0, Path("runs"))
    _, pre_co = load_row(ROOT / "recipe_search" / "pre_co_D100.yaml", [], 0, Path("runs"))
    assert goal.data.instruction == "goal_code" and plain.output_dir == pre_co.output_dir  # one shared run
    assert load_spec("pilot_faithful_fine", ROOT).diagnose is None
    # the DAgger pilot: baseline and FINE of each policy get the same rounds
    dagger = [load_row(path, [], 0, Path("runs")) for path in load_spec("dagger_pilot", ROOT).rows]
    assert {(row["policy"], row["method"]) for row, _ in dagger} == {(p, m) for p in ("discrete", "continuous")
                                                                     for m in ("baseline", "fine")}
    assert len({cfg.dagger for _, cfg in dagger}) == 1 and dagger[0][1].dagger.rounds == 3
    # the DAgger recipe search changes the rollouts only: its round 0 is the pilot's discrete baseline's
    (greedy_row, greedy), = [load_row(p, [], 0, Path("runs")) for p in load_spec("dagger_recipe", ROOT).rows]
    (pilot,) = [cfg for row, cfg in dagger if (row["policy"], row["method"]) == ("discrete", "baseline")]
    assert (greedy.dagger.beta, greedy.dagger.learner) == (0.0, "greedy") and greedy.dagger.rounds == 3
    assert replace(greedy, dagger=pilot.dagger, output_dir=pilot.output_dir, name=pilot.name) == pilot
    # the protocol pilot's D100 baseline is the recipe search's pre_co_D100: one run
    a = load_row(ROOT / "protocol_pilot" / "base_D100.yaml", [], 0, Path("runs"))[1]
    b = load_row(ROOT / "recipe_search" / "pre_co_D100.yaml", [], 0, Path("runs"))[1]
    assert a.output_dir == b.output_dir


def _experiment(root, experiment: str, row: str = "") -> None:
    """``root/t/``: an experiment.yaml with ``experiment`` after its title and seeds, one row file."""
    (root / "t").mkdir(exist_ok=True)
    (root / "t" / "experiment.yaml").write_text("title: t\nseeds: [0]\n" + experiment)
    (root / "t" / "r.yaml").write_text("row: {policy: discrete, budget: 70, method: fine}\n" + row)


def test_a_malformed_diagnose_section_is_refused(tmp_path):
    _experiment(tmp_path, "diagnose: {samples: 10, colour: 1}\n")
    with pytest.raises(ConfigError, match=r"experiment.yaml: diagnose must be a mapping with fields from"):
        load_spec("t", tmp_path)
    _experiment(tmp_path, "diagnose: {samples: 0}\n")
    with pytest.raises(ConfigError, match=r"experiment.yaml: diagnose: samples must be an integer >= 1, got 0"):
        load_spec("t", tmp_path)
    _experiment(tmp_path, "", "diagnose: [pairs]\n")
    with pytest.raises(ConfigError, match=r"r.yaml: diagnose must be a mapping"):
        load_row(load_spec("t", tmp_path).rows[0], [], 0, tmp_path)


def test_budget_table_rows():
    spec = load_spec("budget_table", ROOT)
    rows = {(r["policy"], r["budget"], r["method"]) for r in (load_row(p, [], 0, Path("r"))[0] for p in spec.rows)}
    assert rows == {(p, b, m) for p in ("discrete", "continuous") for b in (100, 70, 30) for m in ("baseline", "fine", "control")}


def test_identical_rows_share_a_run_and_seeds_do_not():
    a = load_row(ROOT / "budget_table" / "discrete_70_fine.yaml", [], 0, Path("runs"))[1]
    b = load_row(ROOT / "branch_ablation" / "b70_fine.yaml", [], 0, Path("runs"))[1]
    c = load_row(ROOT / "branch_ablation" / "b70_fine.yaml", [], 1, Path("runs"))[1]
    d = load_row(ROOT / "branch_ablation" / "b70_explicit.yaml", [], 0, Path("runs"))[1]
    assert a.output_dir == b.output_dir and len({b.output_dir, c.output_dir, d.output_dir}) == 3
    assert load_row(ROOT / "branch_ablation" / "b70_fine.yaml", ["train.epochs=2"], 0, Path("runs"))[1].output_dir != b.output_dir
    assert load_row(ROOT / "design_choices" / "full.yaml", [], 0, Path("runs"))[1].output_dir == a.output_dir
    drop = load_row(ROOT / "design_choices" / "full_no_detector.yaml", [], 0, Path("runs"))[1]
    assert drop.fine.method == "fine" and drop.fine.location_cue == "none"
    assert drop.output_dir != a.output_dir


def test_claims_name_rows_of_their_experiment():
    for name in ("branch_ablation", "design_choices"):
        spec = load_spec(name, ROOT)
        methods = {load_yaml(p)["row"]["method"] for p in spec.rows}
        assert spec.claims and all({c["better"], c["worse"]} <= methods for c in spec.claims), name


def test_a_malformed_claim_is_refused(tmp_path):
    _experiment(tmp_path, "claims:\n  - {better: fine}\n")
    with pytest.raises(ConfigError, match=r"claims\[0\] must be a mapping with better, worse, paper"):
        load_spec("t", tmp_path)
    (tmp_path / "t" / "experiment.yaml").write_text(
        "title: t\nseeds: [0]\nclaims:\n  - {better: fine, worse: placebo, paper: p}\n")
    with pytest.raises(ConfigError, match=r"claims\[0\] names method\(s\) \['placebo'\] that no row has"):
        load_spec("t", tmp_path)


def test_unknown_experiment_lists_known_ones():
    with pytest.raises(ConfigError, match="known experiments: branch_ablation, budget_table"):
        load_spec("table9", ROOT)


def test_row_without_record_is_refused(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "experiment.yaml").write_text("title: t\nseeds: [0, 1, 2]\n")
    (tmp_path / "x" / "r.yaml").write_text("fine: {method: baseline}\n")
    spec = load_spec("x", tmp_path)
    with pytest.raises(ConfigError, match="needs a 'row:' mapping"):
        load_row(spec.rows[0], [], 0, tmp_path)
    (tmp_path / "x" / "r.yaml").write_text("row: {policy: d, budget: 70, method: fine}\nfine: {colour: 1}\n")
    with pytest.raises(ConfigError, match="known fields"):
        load_row(spec.rows[0], [], 0, tmp_path)


def test_summary_rows_from_several_processes_are_merged(tmp_path):
    import multiprocessing as mp

    from finevln.core.io import read_json
    from finevln.runner.jobs import add_summary_row

    path = tmp_path / "summary.json"
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_write_rows, args=(path, w)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    rows = read_json(path)
    assert sorted((r["row"], r["seed"]) for r in rows) == sorted((f"r{w}", s) for w in range(3) for s in range(5))
    add_summary_row(path, {"row": "r0", "seed": 0, "SR": 1.0})  # the same row and seed replaces
    rows = read_json(path)
    assert len(rows) == 15 and [r["SR"] for r in rows if (r["row"], r["seed"]) == ("r0", 0)] == [1.0]


def _write_rows(path, worker):
    from finevln.runner.jobs import add_summary_row

    for seed in range(5):
        add_summary_row(path, {"row": f"r{worker}", "seed": seed, "SR": 0.0})


def test_a_run_locked_by_another_process_is_skipped(tmp_path):
    from finevln.core.locks import flock
    from finevln.runner.jobs import RUN_LOCK

    with flock(tmp_path / "run" / RUN_LOCK, blocking=False) as first:
        assert first
        with flock(tmp_path / "run" / RUN_LOCK, blocking=False) as second:  # a second open file = another holder
            assert not second
    with flock(tmp_path / "run" / RUN_LOCK, blocking=False) as again:
        assert again


def test_run_key_hashes_the_resolved_config_with_its_schema():
    from dataclasses import replace

    from finevln.core.config import config_hash, run_key, to_dict
    from finevln.train.config import CONFIG_SCHEMA, ExperimentConfig

    cfg = ExperimentConfig()
    assert to_dict(cfg)["schema"] == CONFIG_SCHEMA and run_key(cfg) == config_hash(to_dict(cfg))
    other = replace(cfg, grounding=replace(cfg.grounding, object_view_prob=0.5))
    assert run_key(other) != run_key(cfg)  # every field is part of the key, at any value
    # The key of table 1's discrete 100% baseline at seed 0 under CONFIG_SCHEMA 2. The committed
    # summaries name their runs by the keys of schema 1 (d226da1ff490437a for this row): recorded
    # identifiers of runs made before the re-key. If this fails, a change gave every run a new key
    # (a field added, renamed or removed): update it here, and raise CONFIG_SCHEMA if a field was
    # renamed or removed (run directories of the old layout are then refused by name).
    row = load_row(ROOT / "budget_table" / "discrete_100_baseline.yaml", ["train.progress=false"], 0, Path("runs"))[1]
    assert Path(row.output_dir).name == "d84c05e459cf4653"


def _two_tables(tmp_path, eval_split="val_unseen"):
    import json

    for name, split in (("first", "val_unseen"), ("second", eval_split)):
        (tmp_path / "exp" / name).mkdir(parents=True)
        (tmp_path / "exp" / name / "experiment.yaml").write_text(f"title: {name}\nseeds: [0]\neval_split: {split}\n")
        (tmp_path / "exp" / name / f"{name}_row.yaml").write_text(
            "row: {policy: discrete, budget: 70, method: baseline}\nfine: {method: baseline}\n")
    _, cfg = load_row(tmp_path / "exp" / "second" / "second_row.yaml", [], 0, tmp_path / "runs")
    key = Path(cfg.output_dir).name
    (tmp_path / "results" / "first").mkdir(parents=True)
    entry = {"policy": "discrete", "budget": 70, "method": "baseline", "row": "first_row", "seed": 0, "episodes": 2,
             "NE": 4.0, "OS": 0.5, "SR": 0.5, "SPL": 0.4, "nDTW": 0.3, "sDTW": 0.2, "episodes_failed": 0,
             "run_dir": str(tmp_path / "runs" / key), "eval_split": "val_unseen",
             "eval_dir": str(tmp_path / "runs" / key / "eval_val_unseen")}
    (tmp_path / "results" / "first" / "summary.json").write_text(json.dumps([entry]))
    lines = [json.dumps({"run": "first_row@0", "episode_id": e, "NE": 4.0, "OS": 1.0 * k, "SR": 1.0 * k, "SPL": 0.8 * k,
                         "nDTW": 0.3, "sDTW": 0.2 * k}) for k, e in enumerate(("ep1", "ep2"))]
    (tmp_path / "results" / "first" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return cfg


def test_a_row_another_table_finished_is_reused_without_its_run_directory(tmp_path, monkeypatch):
    import finevln.eval.evaluator as evaluator
    import finevln.train.loop as loop
    from finevln.core.io import read_json
    from finevln.eval.report import collect_episodes
    from finevln.runner.reproduce import find_shared, run_experiment

    cfg = _two_tables(tmp_path)
    spec = load_spec("second", tmp_path / "exp")
    found = find_shared(tmp_path / "results" / "second", spec, 0, Path(cfg.output_dir).name, tmp_path / "exp")
    assert found is not None and found[0] == "first" and set(found[2]) == {"ep1", "ep2"}
    assert find_shared(tmp_path / "results" / "second", spec, 0, "0" * 16, tmp_path / "exp") is None

    def refuse(*a, **k):
        raise AssertionError("a shared row must not be trained or evaluated again")

    monkeypatch.setattr(loop, "train", refuse)
    monkeypatch.setattr(evaluator, "evaluate", refuse)
    run_experiment("second", results_dir=tmp_path / "results" / "second", runs_dir=tmp_path / "runs",
                   experiments_root=tmp_path / "exp", log=lambda m: None)
    rows = read_json(tmp_path / "results" / "second" / "summary.json")
    assert [(r["row"], r["seed"], r["SR"], r["shared_with"]) for r in rows] == [("second_row", 0, 0.5, "first/first_row")]
    episodes = collect_episodes(rows, tmp_path / "results" / "second" / "episodes.jsonl")
    assert episodes["second_row@0"]["ep2"]["SR"] == 1.0  # copied into this table's cache (no run directory here)
    assert (tmp_path / "results" / "second" / "report.md").is_file()


def test_a_row_evaluated_another_way_is_not_reused(tmp_path):
    from finevln.runner.reproduce import find_shared

    cfg = _two_tables(tmp_path, eval_split="val_seen")
    spec = load_spec("second", tmp_path / "exp")
    assert find_shared(tmp_path / "results" / "second", spec, 0, Path(cfg.output_dir).name, tmp_path / "exp") is None
