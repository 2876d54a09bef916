"""``scripts/diagnose_stop.py``: the stop head's ranking (AUROC) and calibration against its
threshold, on known scores."""

import importlib.util
import math
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "diagnose_stop.py"


def _script():
    spec = importlib.util.spec_from_file_location("diagnose_stop", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_auroc_ranks_and_counts_ties_half():
    m = _script()
    labels = torch.tensor([True, True, False, False, False])
    assert m.auroc(torch.tensor([0.9, 0.8, 0.1, 0.2, 0.3]), labels) == 1.0
    assert m.auroc(torch.tensor([0.1, 0.2, 0.9, 0.8, 0.7]), labels) == 0.0
    assert m.auroc(torch.full((5,), 0.4), labels) == 0.5
    assert math.isnan(m.auroc(torch.tensor([0.1, 0.2]), torch.tensor([False, False])))


def test_summary_separates_ranking_from_crossing_the_threshold():
    """A head that ranks every STOP frame first but never reaches the threshold: AUROC 1, and
    no frame above it, which is the closed-loop failure (it never stops)."""
    m = _script()
    p = torch.tensor([0.3, 0.05, 0.02, 0.25, 0.04, 0.01])
    stop = torch.tensor([True, False, False, True, False, False])
    to_go = torch.tensor([0, 1, 2, 0, 1, 2])
    s = m.summarise(p, stop, to_go, threshold=0.5)
    assert s["auroc"] == 1.0 and s["above_threshold_at_stop"] == 0.0 and s["above_threshold_elsewhere"] == 0.0
    assert s["stop_frames"] == 2 and abs(s["p_stop_at_stop"]["mean"] - 0.275) < 1e-6
    assert abs(s["p_stop_by_steps_to_go"]["1"] - 0.045) < 1e-6
    assert m.summarise(p, stop, to_go, threshold=0.2)["above_threshold_at_stop"] == 1.0
