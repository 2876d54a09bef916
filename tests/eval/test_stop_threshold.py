"""The stop decision chosen at evaluation time (``finevln eval --stop-threshold P``, issue 33
item 4: the continuous head's threshold, and the discrete head's STOP, chosen on val_seen): the
heads' rule, and the command's folder, identity and refusals on a tiny trained run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from finevln.backbones import build_backbone
from finevln.core.actions import Action
from finevln.train.sources.base import random_nav_batch

from backbone_helpers import tiny_backbone

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def dims():
    from finevln.core.batch import DataDims

    torch.set_num_threads(1)
    return DataDims(feature_dim=16, grid_hw=(4, 4), text_dim=16, semantic_dim=16, geometric_dim=4, num_slots=3,
                    history_frames=2, chunk=4, has_fine_targets=True)


def _states(backbone, dims, n=16):
    batch = random_nav_batch(dims, n, with_fine=False)
    ctx = backbone.encode_context(batch)
    return backbone.query_states(backbone.run_lm(ctx.inputs_embeds, ctx.mask4d, ctx.position_ids), ctx)


def test_the_discrete_threshold_stops_exactly_above_it_and_otherwise_moves(dims):
    torch.manual_seed(0)
    head = build_backbone(tiny_backbone("discrete"), dims.feature_dim, dims.grid_hw).eval()
    with torch.no_grad():
        h = _states(head, dims)
        logits = head.logits(h, None)[:, 0]
    p_stop = torch.softmax(logits, -1)[:, Action.STOP]
    assert torch.equal(head.act(h, None), logits.argmax(-1))  # None: the argmax, as before
    thr = float(p_stop.median())
    got = head.act(h, None, stop_threshold=thr)
    others = logits.clone()
    others[:, Action.STOP] = float("-inf")
    want = torch.where(p_stop > thr, torch.zeros_like(got), others.argmax(-1))
    assert torch.equal(got, want)
    assert (got == Action.STOP).any() and (got != Action.STOP).any()
    assert (head.act(h, None, stop_threshold=1 - 1e-7) != Action.STOP).all()


def test_the_continuous_threshold_replaces_the_configured_one(dims):
    torch.manual_seed(0)
    head = build_backbone(tiny_backbone("continuous"), dims.feature_dim, dims.grid_hw).eval()
    h = _states(head, dims, 4)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    traj, p = head.act(h, None, g())
    traj2, decided = head.act(h, None, g(), stop_threshold=float(p[0]) - 1e-4)
    assert torch.equal(traj, traj2) and decided.tolist() == (p > float(p[0]) - 1e-4).float().tolist()
    assert head.to_command((traj2[:1], decided[:1]))[2] is True
    _, never = head.act(h, None, g(), stop_threshold=1 - 1e-7)
    assert head.to_command((traj[:1], never[:1]))[2] is False


def test_eval_with_a_stop_threshold_writes_its_own_folder_and_identity(tiny_pipeline, tmp_path, capsys):
    from finevln.cli import main
    from finevln.cli.demo import TINY_OVERRIDES
    from finevln.train.config import load_experiment
    from finevln.train.loop import train

    run = tmp_path / "run"
    cfg = load_experiment(REPO / "experiments" / "base_discrete.yaml", [
        f"data.root={tiny_pipeline}", f"data.store={tiny_pipeline / 'prepared'}", "data.budget=D100",
        "fine.method=baseline", "grounding.pretrain=false", "grounding.cotrain_weight=0", *TINY_OVERRIDES,
        f"output_dir={run}", "name=t", "train.steps=2", "train.ckpt_every=2"])
    train(cfg, resume=False)
    assert main(["eval", str(run), "--split", "val_seen", "--limit", "1", "--workers", "1", "--no-progress",
                 "--stop-threshold", "1.5"]) == 2
    assert "--stop-threshold 1.5" in capsys.readouterr().err
    assert main(["eval", str(run), "--split", "val_seen", "--limit", "1", "--workers", "1", "--no-progress",
                 "--stop-threshold", "0.999999"]) == 0
    out = run / "eval_val_seen_stop0.999999"
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["stop_threshold"] == pytest.approx(0.999999)
    assert summary["identity"]["stop_threshold"] == pytest.approx(0.999999)
    # a threshold no softmax reaches: the policy never stops (it runs to the step limit)
    rows = [json.loads(l) for p in out.glob("episodes.rank*.jsonl") for l in p.read_text().splitlines() if l]
    assert rows and all(not r["called_stop"] for r in rows)
