"""``finevln.eval.diagnose_stop`` (``finevln diagnose`` on a continuous run): the stop head's
ranking (AUROC) and calibration against its threshold, on known scores."""

import math

import torch

from finevln.eval import diagnose_stop


def _script():
    return diagnose_stop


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


class _StopFromStep:
    """A policy whose p(stop) is a known function of the frame: step_index / 100."""

    def act(self, batch):
        return None, batch.step_index.float() / 100


class _Frames:
    """A synthetic split behind the attribute the diagnosis reads steps-to-go from."""

    def __init__(self):
        from finevln.train.config import SyntheticDataConfig
        from finevln.train.sources.base import SyntheticDataset

        self.prepared = self
        self.data = SyntheticDataset(SyntheticDataConfig(num_episodes=3, episode_length=7), num_slots=2,
                                     history_frames=2, chunk=1)

    def __len__(self):
        return len(self.data)

    def __getitem__(self, i):
        return self.data[i]

    def steps_to_go(self, i):
        e, t = self.data.index[i]
        return len(self.data.episodes[e]["actions"]) - 1 - t


def test_stop_probabilities_are_the_policys_own_and_line_up_with_the_frames():
    m = _script()
    ds = _Frames()
    p, stop, to_go = m.stop_probabilities(_StopFromStep(), ds, samples=len(ds), batch=4)
    steps = torch.tensor([t for _, t in ds.data.index], dtype=torch.float32)
    assert torch.allclose(p, steps / 100)
    assert to_go.tolist() == [ds.steps_to_go(i) for i in range(len(ds))]
    assert stop.tolist() == [float(ds[i]["stop"]) == 1.0 for i in range(len(ds))]
