"""``finevln.eval.diagnose`` (``finevln diagnose``): the input-reliance probe (swapping an input
the policy reads changes its actions, swapping one it ignores does not), the shared-start pair
frames, and the headline numbers an experiment's summary row keeps."""

import torch
from torch import nn

from finevln.train.config import SyntheticDataConfig
from finevln.train.sources.base import SyntheticDataset
from finevln.eval import diagnose as diagnose_module


def _script():
    return diagnose_module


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


class _Pairs:
    """Two shared-start pairs: member 1 has member 0's views, history and expert actions up to
    step 3, where its action differs; its instruction differs throughout."""

    def __init__(self):
        import numpy as np

        self.base = SyntheticDataset(SyntheticDataConfig(num_episodes=4, episode_length=8), num_slots=2,
                                     history_frames=2, chunk=1)
        n = [len(self.base.episodes[e - e % 2]["actions"]) for e in range(4)]
        self.entries = [{"episode_id": f"ep{e}", "num_frames": k} for e, k in enumerate(n)]
        self._ep = np.repeat(np.arange(4), n)
        self._t = np.concatenate([np.arange(k) for k in n])
        self.first = [int(v) for v in np.cumsum([0, *n])[:4]]
        self.base_first = [i for i, (e, t) in enumerate(self.base.index) if t == 0]

    def __len__(self):
        return len(self._ep)

    def __getitem__(self, i):
        e, t = int(self._ep[i]), int(self._t[i])
        s = dict(self.base[self.base_first[e - e % 2] + t])  # the pair's first member's frame
        if e % 2:
            s["instruction_ids"] = s["instruction_ids"] + 1
            if t == 3:
                s["action"] = torch.tensor(int(s["action"]) % 3 + 1)  # differs from the partner's
        return s


class _Acts:
    """A policy whose greedy action is a function of one batch field."""

    def __init__(self, reads_instruction: bool):
        self.reads_instruction = reads_instruction

    def act(self, batch):
        if self.reads_instruction:
            return (batch.instruction_ids[:, 0] % 3 + 1)[:, None]
        return (1 + (batch.current_features.flatten(1).sum(1) > 0).long())[:, None]


def test_pair_divergence_frames_separate_a_policy_that_reads_the_instruction():
    mod = _script()
    data = _Pairs()
    groups = [data.first[0:2], data.first[2:4]]
    reads = mod.pair_divergence_frames(_Acts(True), data, groups)
    assert reads["groups"] == 2 and reads["groups_diverging"] == 2
    assert reads["mean_divergence_step"] == 3.0  # the first step where the expert actions differ
    assert reads["groups_policy_differs"] == 1.0
    looks = mod.pair_divergence_frames(_Acts(False), data, groups)
    assert looks["groups_policy_differs"] == 0.0  # same view and history: the same action
    assert looks["accuracy"] <= 0.5  # at most one member of each pair can be right


def test_headline_keeps_the_reliance_and_probe_numbers_of_a_diagnosis():
    out = {"input_reliance": {"as given": {"accuracy": 0.6, "nll": 0.9, "agreement": 1.0},
                              "instruction swapped": {"accuracy": 0.5, "nll": 1.1, "agreement": 0.75}},
           "grounding_probe": {"exist": {"probe_accuracy": 0.8, "majority": 0.7}}}
    h = diagnose_module.headline(out)
    assert h["changed_under_swap"] == 0.25 and abs(h["nll_rise"] - 0.2) < 1e-12
    assert h["teacher_forced_accuracy"] == 0.6 and h["probe_exist"] == 0.8
    assert h["probe_where"] is None and h["pairs_told_apart"] is None
    assert diagnose_module.headline({"train": {}}) == {}  # a stop-head diagnosis has no reliance


def test_the_instruction_swap_is_kept_frame_by_frame_and_reads_back(tmp_path):
    mod = _script()
    data = SyntheticDataset(SyntheticDataConfig(num_episodes=6, episode_length=12), num_slots=2, history_frames=2, chunk=1)
    swaps: list = []
    rel = mod.input_reliance(_ReadsOne("instruction_ids"), data, samples=48, batch=16, swaps=swaps)
    assert len(swaps) == 48
    same = sum(r["action"] == r["swapped"] for r in swaps) / len(swaps)
    assert same == rel["instruction swapped"]["agreement"] < 1.0  # the rows are the frames the table counts
    assert all(abs(sum(r["p"]) - 1) < 1e-3 and r["action"] == max(range(4), key=r["p"].__getitem__) for r in swaps)
    first = swaps[:16]  # one batch: frame i read the instruction of frame i - 8
    for i, r in enumerate(first):
        donor = first[(i - 8) % 16]
        assert (r["donor_episode_index"], r["donor_step"]) == (donor["episode_index"], donor["step"])
    from finevln.eval.diagnose_swaps import SWAPS_FILE, read_swaps, write_swaps

    path = write_swaps(tmp_path / SWAPS_FILE, swaps, data, "val_seen")
    back = read_swaps(path)
    assert sum(len(v) for v in back.values()) == 48 and all(r["split"] == "val_seen" for v in back.values() for r in v)
    assert all([r["step"] for r in v] == sorted(r["step"] for r in v) for v in back.values())


def test_stuck_episodes_are_told_apart_by_what_they_did_there():
    """The closed-loop section's stuck count: an episode that never stopped and spent its last
    >= STUCK_STEPS steps at one position, split into pressing FORWARD into a wall and turning."""
    from finevln.eval.diagnose import STUCK_STEPS, stuck_episodes

    n = STUCK_STEPS
    moving = [[0.0, 0.1 * i] for i in range(5)]

    def row(still, actions, stopped=False):
        return {"called_stop": stopped, "trajectory": moving + [moving[-1]] * still, "actions": actions}

    rows = [row(n, [1] * 4 + [1] * n),                      # pressed into a wall for its last n steps
            row(n + 5, [1] * 4 + [2, 3] * ((n + 5) // 2) + [2] * ((n + 5) % 2)),  # turning in place
            row(n - 1, [1] * (n + 3)),                      # one step short of stuck
            row(n, [1] * 4 + [1] * (n - 1) + [0], stopped=True),  # stopped: not stuck
            {"called_stop": False, "trajectory": moving + [moving[-1]] * n}]  # no actions recorded
    assert stuck_episodes(rows) == {"episodes": 3, "forward_blocked": 1, "turning": 1, "unknown": 1,
                                    "median_final_still_steps": n}
    assert stuck_episodes([]) == {"episodes": 0, "forward_blocked": 0, "turning": 0, "unknown": 0,
                                  "median_final_still_steps": 0}


def test_the_headline_keeps_the_stuck_share_of_the_closed_loop():
    from finevln.eval.diagnose import headline

    rel = {"as given": {"accuracy": 0.6, "nll": 0.9, "agreement": 1.0},
           "instruction swapped": {"accuracy": 0.5, "nll": 1.0, "agreement": 0.75}}
    stuck = {"episodes": 11, "forward_blocked": 9, "turning": 2, "unknown": 0, "median_final_still_steps": 130}
    h = headline({"input_reliance": rel, "closed_loop": {"episodes": 20, "stuck": stuck}})
    assert h["stuck"] == 0.55 and abs(h["changed_under_swap"] - 0.25) < 1e-12
    assert "stuck" not in headline({"input_reliance": rel})  # no closed loop read: no share
