"""The objectives' wiring: the loop's step is Eq. (total) (plus the grounding co-training) as one
would write it by hand, for the baseline, FINE with the gradient balance and per-group clipping,
and FINE with the co-training; resume restores each objective's state exactly (also from a rank
state written before objectives kept their own); a new objective plugs in through the table's
hooks, called in the documented order. Within one process only: nothing here compares floats
across machines."""

import copy
import csv
import json
import math
import shutil

import pytest
import torch

from finevln.core.config import ConfigError
from finevln.core.state import load_state, save_state
from finevln.fine.module import training_only_parameters
from finevln.fine.schedule import loss_weights
from finevln.qa_pretraining.model import qa_loss
from finevln.train.config import load_experiment
from finevln.train.sources.base import SyntheticDataset, collate_samples
from finevln.train.distributed import DistInfo
from finevln.train.loop import StepParts, autocast_for, build_optimizer, make_policy, train, train_step
from finevln.train.objectives import (OBJECTIVES, Objective, ObjectiveBase, ObjectiveSetup, build_objectives, clip_limit,
                                      objective_names, parameter_groups)
from finevln.train.objectives.fine import FineObjective

from train_helpers import TINY

CPU = DistInfo(0, 1, 0, torch.device("cpu"))
METHODS = {
    "baseline": ["fine.method=baseline"],
    "fine": ["fine.method=fine", "train.grad_norm_every=2", "fine.aux_grad_ratio=0.5"],
    # the co-training asks about the benchmark's houses: the config names a store, the test hands
    # the trainer synthetic batches and a synthetic question bank (``fake_bank``)
    "fine_cotrain": ["fine.method=fine", "train.grad_norm_every=2", "fine.aux_grad_ratio=0.5", "data.source=store",
                     "grounding.cotrain_weight=0.5", "grounding.cotrain_batch=4"],
}


def tiny(*overrides):
    return load_experiment(TINY, list(overrides))


def fake_bank(dims, questions=24, pairs=6, vocab=2048, seed=0):
    """A question bank with the synthetic data's frame shapes (answers each type may give)."""
    from finevln.qa_pretraining.bank import GroundingBank
    from finevln.qa_pretraining.questions import ANSWERS, QUESTION_TYPES, TYPE_ANSWERS

    g = torch.Generator().manual_seed(seed)
    qtypes = torch.randint(len(QUESTION_TYPES), (questions,), generator=g)
    answers = torch.tensor([ANSWERS.index(TYPE_ANSWERS[QUESTION_TYPES[int(q)]][0]) for q in qtypes])
    mask = torch.ones(questions, 5, dtype=torch.bool)
    mask[::2, 3:] = False
    patches = dims.grid_hw[0] * dims.grid_hw[1]
    return GroundingBank(features=torch.randn(2 * pairs, patches, dims.feature_dim, generator=g).half(),
                         question_ids=torch.randint(1, vocab, (questions, 5), generator=g) * mask,
                         question_mask=mask, answers=answers, qtypes=qtypes,
                         pairs=torch.randint(pairs, (questions,), generator=g),
                         uses_history=torch.rand(questions, generator=g) < 0.5, meta={})


@pytest.fixture
def synthetic_bank(monkeypatch):
    """``ensure_bank`` hands out a synthetic bank (and no vision tower is loaded)."""
    import finevln.qa_pretraining.pretrain as pretrain

    banks = {}

    def ensure_bank(data_root, split, g, tower, tower_hash, max_tokens, **_):
        return banks["bank"]

    monkeypatch.setattr(pretrain, "load_tower_with_hash", lambda _dir: (None, "synthetic"))
    monkeypatch.setattr(pretrain, "ensure_bank", ensure_bank)
    return banks


def synthetic_data(cfg):
    return SyntheticDataset(cfg.data.synthetic, num_slots=cfg.fine.num_slots,
                            history_frames=cfg.backbone.vlm.history_frames, chunk=cfg.chunk)


def test_the_table_and_which_objectives_a_config_trains():
    assert list(OBJECTIVES) == ["fine", "grounding_cotrain"]
    assert objective_names(tiny(*METHODS["baseline"])) == ["fine"]  # Eq. (total) with w_e = w_i = 0
    assert objective_names(tiny(*METHODS["fine_cotrain"])) == ["fine", "grounding_cotrain"]
    cfg = tiny()
    with pytest.raises(ConfigError, match="unknown objective 'progress'; known objectives: fine, grounding_cotrain"):
        build_objectives(make_policy(cfg, synthetic_data(cfg).dims), ObjectiveSetup(cfg, CPU, 12), ["progress"])


def test_every_objective_has_every_hook_and_is_wired_in_these_tests():
    hooks = [name for name in dir(Objective) if not name.startswith("_")]
    assert {"loss", "before_backward", "after_backward", "before_optimizer_step", "state_dict"} <= set(hooks)
    for cls in OBJECTIVES.values():
        assert all(callable(getattr(cls, hook, None)) for hook in hooks), cls
    assert {n for overrides in METHODS.values() for n in objective_names(tiny(*overrides))} == set(OBJECTIVES)


def outputs_depend_on(name, param):
    """The entries of a parameter that change what the policy computes: all but an attention's
    key bias (``in_proj_bias[E:2E]``), which adds the same q.b_k to every score of a query, so the
    softmax removes it and its gradient is 0 up to rounding, a noise that AdamW's normalisation
    turns into lr-sized steps wherever a sum is taken in another order (the gradient balance
    backpropagates term by term; OAE and QPool never form q.b_k, so theirs is exactly 0)."""
    keep = torch.ones_like(param, dtype=torch.bool)
    if name.endswith("in_proj_bias"):
        e = param.shape[0] // 3
        keep[e:2 * e] = False
    return keep


def reference_step(twin, head, opt, batch, k, cfg, total, bank):
    """One step written out by hand: Eq. (total) with the schedule's weights (+ the co-training's
    weighted L_qa), the gradient balance every N steps, the heads clipped as their own group."""
    w = loss_weights(k, total, cfg.fine)
    twin.train()
    out = twin(batch, phase=w.phase)
    loss = w.total(out.action_loss, out.aux["exp"], out.aux["imp"])  # Eq. (total)
    logged = {"loss": None, "L_action": float(out.action_loss.detach()), "L_exp": float(out.aux["exp"].detach()),
              "L_imp": float(out.aux["imp"].detach()), "w_a": w.w_a, "w_e": w.w_e, "w_i": w.w_i}
    if head is not None:
        gen = torch.Generator().manual_seed((cfg.train.seed * 1_000_003 + k) * 64 + 0)  # (seed, step, rank)
        idx = torch.randint(len(bank), (cfg.grounding.cotrain_batch,), generator=gen)
        l_qa, _ = qa_loss(twin.backbone.vlm, head, bank.batch(idx, cfg.backbone.vlm.history_frames))
        loss = loss + cfg.grounding.cotrain_weight * l_qa
        logged["L_qa"] = float(l_qa.detach())
    logged["loss"] = float(loss.detach())
    opt.zero_grad(set_to_none=True)
    every = cfg.train.grad_norm_every
    if twin.fine is not None and every and k % every == 0 and (w.w_e or w.w_i):
        shared = [p for p in twin.backbone.parameters() if p.requires_grad]
        scale = float(twin.fine.aux_grad_scale)

        def norm(term):
            grads = torch.autograd.grad(term, shared, retain_graph=True, allow_unused=True)
            return math.sqrt(sum(float((g ** 2).sum()) for g in grads if g is not None))

        gn = {"gn_action": norm(w.w_a * out.action_loss), "gn_exp": norm(w.w_e * out.aux["exp"]) / scale,
              "gn_imp": norm(w.w_i * out.aux["imp"]) / scale}
        twin.fine.aux_grad_scale.fill_(min(1.0, cfg.fine.aux_grad_ratio * gn["gn_action"] / (gn["gn_exp"] + gn["gn_imp"])))
        logged.update(gn, aux_grad_scale=float(twin.fine.aux_grad_scale))
    loss.backward()
    params = [p for g in opt.param_groups for p in g["params"]]
    heads = {id(p) for p in training_only_parameters(twin.fine)} if twin.fine is not None else set()
    if heads:
        logged["grad_norm_heads"] = float(torch.nn.utils.clip_grad_norm_([p for p in params if id(p) in heads],
                                                                         clip_limit(cfg)))
    logged["grad_norm"] = float(torch.nn.utils.clip_grad_norm_([p for p in params if id(p) not in heads], clip_limit(cfg)))
    opt.step()
    return logged


@pytest.mark.parametrize("method", list(METHODS))
def test_the_step_is_eq_total_as_written_by_hand(method, synthetic_bank):
    cfg = tiny(*METHODS[method])
    data = synthetic_data(cfg)
    total, steps = 8, 4  # phase 2 from step 4: the first steps are phase 1, balance at steps 0 and 2
    torch.manual_seed(0)
    policy = make_policy(cfg, data.dims)
    twin = copy.deepcopy(policy)
    synthetic_bank["bank"] = bank = fake_bank(data.dims)
    objectives = build_objectives(policy, ObjectiveSetup(cfg, CPU, total))
    assert [o.name for o in objectives] == objective_names(cfg)
    head = copy.deepcopy(objectives[1].head) if method == "fine_cotrain" else None
    optimizer = build_optimizer(policy, cfg, CPU.device, parameter_groups(objectives))
    reference = build_optimizer(twin, cfg, CPU.device, {"qa": (cfg.train.lr_lm, list(head.parameters()))} if head else None)
    assert [g["name"] for g in optimizer.param_groups] == [g["name"] for g in reference.param_groups]
    parts = StepParts(model=policy, optimizer=optimizer, scheduler=torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0),
                      objectives=objectives, info=CPU, autocast=autocast_for(cfg, CPU.device), grad_clip=clip_limit(cfg))
    for k in range(steps):
        batch = collate_samples([data[i] for i in range(8 * k, 8 * k + 8)])
        got = train_step(parts, batch, k)
        want = reference_step(twin, head, reference, batch, k, cfg, total, bank)
        extra = {"gn_action", "gn_exp", "gn_imp", "aux_grad_scale", "grad_norm_heads", "L_qa"} - set(want)
        assert not extra & set(got), (k, extra & set(got))  # measured on other steps / by other methods only
        for key, value in want.items():
            assert got[key] == pytest.approx(value, rel=1e-5, abs=1e-7), (method, k, key)
    for (name, a), b in zip(policy.named_parameters(), twin.parameters()):
        keep = outputs_depend_on(name, a)
        # atol 1e-5: AdamW's first steps move an entry by ~lr whatever its gradient's size, so entries
        # whose gradient is near 0 carry the rounding of the sum's order into the weights (~3e-6 here)
        keep = outputs_depend_on(name, a)
        assert torch.allclose(a[keep], b[keep], rtol=1e-5, atol=1e-5), (name, float((a - b)[keep].abs().max()))
    if head is not None:
        assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-6) for a, b in zip(objectives[1].head.parameters(),
                                                                                head.parameters()))


def rows(run):
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in csv.DictReader(open(run / "metrics.csv"))]


def back_to(run, step):
    for p in (run / "checkpoints").glob("step_*"):
        if int(p.name.split("_")[1]) > step:
            shutil.rmtree(p)
    (run / "checkpoints" / "latest.json").write_text(json.dumps({"step": step, "path": f"step_{step:08d}"}))


def test_resume_restores_every_objective_exactly(tmp_path, synthetic_bank):
    """FINE with the co-training and the gradient balance: a run resumed from its step-4
    checkpoint logs every value of the uninterrupted one; so does a resume from a rank state in
    the layout before objectives kept their own (the answer head as ``qa_head``)."""
    cfg = tiny(*METHODS["fine_cotrain"], f"output_dir={tmp_path / 'run'}", "train.steps=8")
    data = synthetic_data(cfg)
    synthetic_bank["bank"] = fake_bank(data.dims)
    result = train(cfg, resume=False, datasets=(data, None))
    full = rows(tmp_path / "run")
    assert len(full) == 8 and {"L_qa", "gn_action", "grad_norm_heads"} <= set(full[0])
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["objectives"] == {"fine": {}, "grounding_cotrain": {"questions": 24}}
    state_file = tmp_path / "run" / "checkpoints" / "step_00000004" / "state_rank0.safetensors"
    state = load_state(state_file)
    assert set(state["objectives"]) == {"fine", "grounding_cotrain"} and state["objectives"]["grounding_cotrain"]["head"]
    shutil.copytree(tmp_path / "run", tmp_path / "legacy")

    back_to(tmp_path / "run", 4)
    train(cfg, datasets=(data, None))
    assert rows(tmp_path / "run") == full

    legacy = copy.deepcopy(state)
    legacy["qa_head"] = legacy.pop("objectives")["grounding_cotrain"]["head"]
    save_state(tmp_path / "legacy" / "checkpoints" / "step_00000004" / "state_rank0.safetensors", legacy)
    back_to(tmp_path / "legacy", 4)
    cfg_legacy = tiny(*METHODS["fine_cotrain"], f"output_dir={tmp_path / 'legacy'}", "train.steps=8")
    train(cfg_legacy, datasets=(data, None))
    assert rows(tmp_path / "legacy") == full
    assert result.last["L_qa"] > 0


class Progress(ObjectiveBase):
    """A sketch of a progress monitor (docs/adding_an_objective.md): a linear head on the pooled
    h_t regresses the share of the episode done; its own optimiser group, a weight, a state."""

    name = "progress"

    def __init__(self, policy, setup):
        super().__init__(policy, setup)
        self.head = torch.nn.Linear(policy.backbone.vlm.hidden_size, 1)
        self.calls, self.steps_seen = [], 0

    def parameter_groups(self):
        return {"progress": (1e-3, list(self.head.parameters()))}

    def forward_kwargs(self, step):
        self.calls.append("forward_kwargs")
        return {}

    def loss(self, ctx, out):
        self.calls.append("loss")
        target = torch.linspace(0, 1, out.h_t.shape[0])
        l_progress = torch.nn.functional.mse_loss(self.head(out.h_t.mean(1)).squeeze(-1), target)
        return {"progress": 0.1 * l_progress}, {"L_progress": float(l_progress.detach())}

    def before_backward(self, ctx, terms):
        self.calls.append("before_backward")
        return {}

    def after_backward(self, ctx, terms):
        self.calls.append("after_backward")
        assert self.head.weight.grad is not None  # the trainer's backward reached the head
        return {}

    def before_optimizer_step(self, ctx, params):
        self.calls.append("before_optimizer_step")
        self.steps_seen += 1
        return params, {}

    def state_dict(self):
        return {"head": self.head.state_dict(), "steps_seen": self.steps_seen}


def test_a_new_objective_plugs_in_through_the_hooks(monkeypatch):
    cfg = tiny("fine.method=fine")
    data = synthetic_data(cfg)
    monkeypatch.setitem(OBJECTIVES, "progress", Progress)
    torch.manual_seed(0)
    policy = make_policy(cfg, data.dims)
    objectives = build_objectives(policy, ObjectiveSetup(cfg, CPU, 8), ["fine", "progress"])
    fine, progress = objectives
    assert isinstance(fine, FineObjective)
    optimizer = build_optimizer(policy, cfg, CPU.device, parameter_groups(objectives))
    assert "progress" in [g["name"] for g in optimizer.param_groups]
    parts = StepParts(model=policy, optimizer=optimizer, scheduler=torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0),
                      objectives=objectives, info=CPU, autocast=autocast_for(cfg, CPU.device), grad_clip=1.0)
    before = progress.head.weight.detach().clone()
    got = train_step(parts, collate_samples([data[i] for i in range(8)]), 0)
    assert progress.calls == ["forward_kwargs", "loss", "before_backward", "after_backward", "before_optimizer_step"]
    assert got["L_progress"] > 0 and "lr_progress" in got and not torch.equal(before, progress.head.weight)
    w = loss_weights(0, 8, cfg.fine)  # the step's loss: Eq. (total), then the new term
    eq_total = w.w_a * got["L_action"] + w.w_e * got["L_exp"] + w.w_i * got["L_imp"]
    assert got["loss"] == pytest.approx(eq_total + 0.1 * got["L_progress"], rel=1e-5)
    assert progress.state_dict()["steps_seen"] == 1
