import json

import pytest

from finevln.datasets.budgets import budget_file, ensure_budgets, load_budget, make_budgets


def episodes(n_scenes=5, per_scene=(1, 2, 3, 7, 12)):
    return [(f"{s}_ep{i:02d}", f"scene{s}") for s in range(n_scenes) for i in range(per_scene[s % len(per_scene)])]


def test_budgets_are_nested_seeded_and_cover_every_scene():
    eps = episodes()
    rec = make_budgets(eps)
    b = {k: set(v["episodes"]) for k, v in rec["budgets"].items()}
    assert b["D30"] <= b["D70"] <= b["D100"] == {e for e, _ in eps}
    scene_of = dict(eps)
    for name, ids in b.items():
        assert {scene_of[e] for e in ids} == {s for _, s in eps}, name
    # per-scene rounding: 12 episodes -> 4 at 30 %, 8 at 70 %; 1 episode -> kept at every budget
    per = {name: sum(scene_of[e] == "scene4" for e in ids) for name, ids in b.items()}
    assert per == {"D30": 4, "D70": 8, "D100": 12}
    assert rec["seed"] == 42 and make_budgets(list(reversed(eps))) == rec  # listing order does not matter
    assert make_budgets(eps, seed=7)["budgets"]["D30"] != rec["budgets"]["D30"]


def test_budget_file_is_shared_and_checked(tmp_path):
    eps = episodes()
    rec = ensure_budgets(tmp_path, eps)
    assert budget_file(tmp_path).is_file()
    assert json.loads(budget_file(tmp_path).read_text())["budgets"]["D70"]["episodes"] == rec["budgets"]["D70"]["episodes"]
    # a second run (e.g. FINE after the baseline) reads the identical subset
    assert load_budget(tmp_path, "D30") == ensure_budgets(tmp_path, eps)["budgets"]["D30"]["episodes"]
    with pytest.raises(ValueError, match="different set"):
        ensure_budgets(tmp_path, eps[:-1])
    with pytest.raises(ValueError, match="known budgets: D30, D70, D100"):
        load_budget(tmp_path, "D50")
    with pytest.raises(ValueError, match="duplicate"):
        make_budgets(eps + eps[:1])
