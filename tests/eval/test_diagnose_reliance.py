"""``scripts/diagnose_policy.py``'s input-reliance probe: swapping an input the policy reads
changes its actions, swapping one it ignores does not."""

import importlib.util
from pathlib import Path

import torch
from torch import nn

from finevln.train.config import SyntheticDataConfig
from finevln.train.datasets.base import SyntheticDataset

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "diagnose_policy.py"


def _script():
    spec = importlib.util.spec_from_file_location("diagnose_policy", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Head(nn.Module):
    def logits(self, h_t, fine_tokens):
        return h_t[:, None]  # (B, C=1, A)


class _ReadsOne:
    """A policy whose logits are a fixed function of one batch field only."""

    def __init__(self, field: str, num_actions: int = 4):
        self.field, self.backbone = field, _Head()
        self.w, self.num_actions = None, num_actions

    def encode(self, batch):
        x = getattr(batch, self.field).float().reshape(batch.batch_size, -1)
        x = x - x.mean(1, keepdim=True)  # no common mode (token ids are all large)
        if self.w is None:
            self.w = torch.randn(x.shape[1], self.num_actions, generator=torch.Generator().manual_seed(0))
        return x @ self.w, None


def test_swapping_the_read_input_changes_actions_and_the_ignored_one_does_not():
    mod = _script()
    data = SyntheticDataset(SyntheticDataConfig(num_episodes=6, episode_length=12), num_slots=2, history_frames=2, chunk=1)
    looks = mod.input_reliance(_ReadsOne("current_features"), data, samples=48, batch=16)
    assert looks["as given"]["agreement"] == 1.0
    assert looks["instruction swapped"]["agreement"] == 1.0  # never read: identical actions and NLL
    assert looks["instruction swapped"]["nll"] == looks["as given"]["nll"]
    assert looks["history swapped"]["agreement"] == 1.0
    assert looks["current view swapped"]["agreement"] < 0.8
    reads = mod.input_reliance(_ReadsOne("instruction_ids"), data, samples=48, batch=16)
    assert reads["current view swapped"]["agreement"] == 1.0
    assert reads["instruction swapped"]["agreement"] < 1.0  # the instruction changes across the episodes
    for v in looks.values():
        assert 0.0 <= v["accuracy"] <= 1.0 and v["nll"] > 0
