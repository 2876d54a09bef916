"""The grounding pretraining stage on the tiny preset: it builds, caches, resumes exactly,
reports held-out accuracy per question type, refuses a checkpoint of another config, and
``finevln train`` starts from it and co-trains on its questions."""

import json

import numpy as np

import pytest
import torch

from finevln.core.config import ConfigError, from_dict
from finevln.qa_pretraining.config import GroundingConfig
from finevln.qa_pretraining.questions import QUESTION_TYPES

pytestmark = pytest.mark.sim

TINY_G = dict(pretrain=True, train_pairs=40, val_pairs=16, steps=8, batch_size=16, warmup_steps=2, ckpt_every=4)


def _cfg(root, *extra):
    from finevln.cli.demo import TINY_OVERRIDES
    from finevln.train.config import load_experiment
    from finevln.runner.reproduce import EXPERIMENTS_DIR

    g = [f"grounding.{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in TINY_G.items()]
    return load_experiment(EXPERIMENTS_DIR / "base_discrete.yaml", [*TINY_OVERRIDES, f"data.root={root}", *g, *extra])


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(path / "vlm.safetensors"))


def test_pretrain_caches_resumes_and_reports(tiny_pipeline, monkeypatch):
    from finevln.qa_pretraining import model as gmodel
    from finevln.qa_pretraining import pretrain as gp

    cfg = _cfg(tiny_pipeline)
    logs = []
    # force: built here, in this process (the demo test may have cached one for the same key with
    # other thread counts), so the resumed run below has a same-process reference
    out = gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding,
                                   log=logs.append, progress=False, force=True)
    meta = json.loads((out / gp.META).read_text())
    assert set(meta["held_out_accuracy"]) == set(QUESTION_TYPES)  # one row per type, next to the majority
    for row in meta["held_out_accuracy"].values():
        assert 0 <= row["accuracy"] <= 1 and 0 < row["majority"] <= 1 and row["n"] > 0
    assert meta["train_bank"]["asked"]["turn"] == 40 and "not_asked" in meta["train_bank"]
    assert meta["held_out_bank"]["split"] == "val_unseen"
    full = _weights(out)

    again = []
    assert gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding,
                                    log=again.append, progress=False) == out
    assert any("reusing" in m for m in again)

    # an interruption after the step-4 checkpoint, then a rerun: the same weights as one run
    for f in out.iterdir():
        if f.name != ".lock" and f.is_file():
            f.unlink()
    real, calls = gmodel.qa_step, {"n": 0}

    def dies_at_step_6(*a, **k):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(gp, "qa_step", dies_at_step_6)
    with pytest.raises(KeyboardInterrupt):
        gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding, progress=False,
                                 log=lambda m: None)
    assert (out / gp.PARTIAL).is_file() and not (out / gp.META).exists()
    monkeypatch.setattr(gp, "qa_step", real)
    resumed = []
    gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding, progress=False,
                             log=resumed.append)
    assert any("resuming at step 4" in m for m in resumed)
    assert not (out / gp.PARTIAL).exists()
    resumed_w = _weights(out)
    assert all(torch.equal(full[k], resumed_w[k]) for k in full)


def test_mismatched_checkpoint_is_refused(tiny_pipeline):
    from finevln.qa_pretraining import pretrain as gp

    cfg = _cfg(tiny_pipeline)
    out = gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding,
                                   progress=False, log=lambda m: None)
    other = _cfg(tiny_pipeline, "backbone.vlm.hidden_size=48", "backbone.vlm.num_heads=2")
    tower, tower_hash = gp.load_tower_with_hash(other.data.tower_dir())
    vlm = gp.build_vlm(other.backbone, tower)
    with pytest.raises(ConfigError, match=r"another config or tokenizer.*backbone\.vlm\.hidden_size: checkpoint 32, now 48"):
        gp.load_pretrained(vlm, out, gp.identity(other.backbone, vlm, tower_hash))
    with pytest.raises(ConfigError, match="vision_tower"):
        gp.load_pretrained(gp.build_vlm(cfg.backbone, tower), out, gp.identity(cfg.backbone, vlm, "another-tower"))
    with pytest.raises(FileNotFoundError, match="missing pretrained.json"):
        gp.load_pretrained(vlm, tiny_pipeline, {})
    # through finevln train: an explicit checkpoint of another config is refused before training
    from finevln.train.loop import train

    bad = _cfg(tiny_pipeline, "backbone.vlm.hidden_size=48", "backbone.vlm.num_heads=2", f"grounding.checkpoint={out}",
               "train.progress=false", f"output_dir={tiny_pipeline.parent / 'refused'}")
    with pytest.raises(ConfigError, match="hidden_size"):
        train(bad)



def _flip_last_byte(path):
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 0x01  # inside the last tensor: still a loadable safetensors file
    path.write_bytes(bytes(raw))


def test_a_tampered_bank_or_checkpoint_is_rebuilt_or_refused(tiny_pipeline, tmp_path):
    import shutil

    from finevln.qa_pretraining import pretrain as gp
    from finevln.qa_pretraining.bank import BANK_FILE, load_bank

    cfg = _cfg(tiny_pipeline)
    out = gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding,
                                   progress=False, log=lambda m: None)
    tower, tower_hash = gp.load_tower_with_hash(cfg.data.tower_dir())
    vlm = gp.build_vlm(cfg.backbone, tower)
    ident = gp.identity(cfg.backbone, vlm, tower_hash)
    copy = tmp_path / "vlm"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns(".lock"))
    _flip_last_byte(copy / gp.WEIGHTS)
    with pytest.raises(ValueError, match="vlm.safetensors: SHA-256 differs from pretrained.json"):
        gp.load_pretrained(vlm, copy, ident)
    # the cache: a tampered checkpoint is pretrained again, a tampered bank built again
    banks = sorted((tiny_pipeline / "grounding_bank").glob("train-*"))
    for bank in banks:
        _flip_last_byte(bank / BANK_FILE)
        with pytest.raises(ValueError, match="bank.safetensors: SHA-256 differs from meta.json"):
            load_bank(bank)
    _flip_last_byte(out / gp.HEAD_WEIGHTS)
    logs = []
    assert gp.ensure_pretrained_vlm(cfg.data.root, cfg.data.tower_dir(), cfg.backbone, cfg.grounding,
                                    progress=False, log=logs.append) == out
    text = "\n".join(logs)
    assert "answer_head.safetensors: SHA-256 differs" in text and "pretraining it again" in text
    assert "grounding bank: rebuilding it" in text
    gp.load_pretrained(vlm, out, ident)
    gp.load_answer_head(out, vlm.hidden_size)

def test_train_starts_from_it_and_cotrains(tiny_pipeline, tmp_path):
    from safetensors.torch import load_file

    from finevln.qa_pretraining import pretrain as gp
    from finevln.train.loop import train

    cfg = _cfg(tiny_pipeline, "grounding.cotrain_weight=0.5", "grounding.cotrain_batch=8", "train.progress=false",
               "fine.method=fine", f"output_dir={tmp_path / 'run'}", "train.ckpt_every=3")
    result = train(cfg)
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["grounding"]["pretrained_vlm"].startswith(str(tiny_pipeline))
    assert list(run["objectives"]) == ["fine", "grounding_cotrain"] and run["objectives"]["grounding_cotrain"]["questions"] > 0
    assert "L_qa" in result.last and 0 <= result.last["qa_acc"] <= 1
    # no QA head in the policy's weights (a training-only part), but in the rank state for resume
    weights = load_file(str(result.checkpoint / "model.safetensors")) if (result.checkpoint / "model.safetensors").exists() else {}
    assert not any(k.startswith("qa") or "answer" in k for k in weights)
    from finevln.train.checkpoint import load_rank_state

    assert load_rank_state(result.checkpoint, 0)["objectives"]["grounding_cotrain"]["head"]
    # resume from the step-3 checkpoint: every logged value (L_qa and qa_acc included) as before
    import csv
    import shutil

    rows = lambda: [{k: v for k, v in r.items() if k != "samples_per_s"}
                    for r in csv.DictReader(open(tmp_path / "run" / "metrics.csv"))]
    full = rows()
    shutil.rmtree(tmp_path / "run" / "checkpoints" / "step_00000006")
    (tmp_path / "run" / "checkpoints" / "latest.json").write_text(json.dumps({"step": 3, "path": "step_00000003"}))
    train(cfg)
    assert rows() == full and "L_qa" in full[-1]


def test_config_errors():
    from finevln.train.config import load_experiment

    with pytest.raises(ConfigError, match=r"grounding.question_types\[1\]: 'colour' is not one of"):
        from_dict(GroundingConfig, {"question_types": ["exist", "colour"]}, "grounding")
    with pytest.raises(ConfigError, match="grounding.question_types: must not be empty"):
        from_dict(GroundingConfig, {"question_types": []}, "grounding")
    with pytest.raises(ConfigError, match="data.source: synthetic has none"):
        load_experiment(None, ["grounding.pretrain=true"], data={"data": {"source": "synthetic"}})
    with pytest.raises(ConfigError, match="not an embedded one"):
        load_experiment(None, ["grounding.cotrain_weight=0.5", "backbone.name=qwen2_5_vl_text"],
                        data={"data": {"source": "store"}})


def test_no_valid_sample_is_reported(tiny_pipeline, monkeypatch):
    from finevln.qa_pretraining import bank as gb
    from finevln.qa_pretraining import pretrain as gp

    cfg = _cfg(tiny_pipeline)
    tower, tower_hash = gp.load_tower_with_hash(cfg.data.tower_dir())
    monkeypatch.setattr(gb, "questions_for_pair", lambda qtypes, *a, **k: ([], {q: 1 for q in qtypes}))
    with pytest.raises(ValueError, match=r"no valid sample for question type\(s\) closer.*could not be asked: \{'closer': 3\}"):
        gb.build_bank(tiny_pipeline, "train", n_pairs=3, seed=0, qtypes=("closer",), min_pixels=20, history_prob=0.5,
                      tower=tower, tokenize=lambda s: [101, 102], out_dir=tiny_pipeline.parent / "nobank",
                      key_inputs={}, log=lambda m: None, progress=False)
    assert not (tiny_pipeline.parent / "nobank" / gb.BANK_FILE).exists()  # nothing half-written
    with pytest.raises(FileNotFoundError, match="val_seen_missing"):
        gb.split_scenes(tiny_pipeline, "val_seen_missing")


def test_object_facing_views_show_named_entities_and_the_default_is_unchanged(tiny_pipeline):
    """grounding.object_view_prob turns a share of the view pairs towards a named entity of the
    room, so that exist / where questions are not mostly about objects out of view; 0 (the
    default) draws exactly the pairs of before and leaves every question bank's key as it was
    (the pretrained checkpoint's key names it, as every pretraining field)."""
    from finevln.qa_pretraining import bank as gb
    from finevln.qa_pretraining import pretrain as gp

    scenes = gb.split_scenes(tiny_pipeline, "train")
    args = (tiny_pipeline, scenes, 24, 0, ("exist", "where"), 20)
    rgb0, q0, _ = gb.render_pairs(*args)
    rgb0b, q0b, _ = gb.render_pairs(*args, object_view_prob=0.0)
    assert np.array_equal(rgb0, rgb0b) and q0 == q0b  # the default: the same draws
    rgb1, q1, _ = gb.render_pairs(*args, object_view_prob=1.0)

    def seen(questions):
        return sum(q.answer != "not_visible" for q in questions if q.qtype == "where")

    assert seen(q1) > seen(q0)  # (at most half: a where question is about an unseen entity half the time)
    g0, g1 = GroundingConfig(), GroundingConfig(object_view_prob=0.5)
    assert "object_view_prob" not in gp._bank_fields(g0, "train") and gp._pretrain_fields(g0)["object_view_prob"] == 0
    assert gp._bank_fields(g1, "train")["object_view_prob"] == 0.5 and gp._pretrain_fields(g1)["object_view_prob"] == 0.5
    assert gp._bank_fields(g1, "val_unseen") == gp._bank_fields(g0, "val_unseen")  # held-out views stay random
    with pytest.raises(ConfigError, match=r"grounding.object_view_prob: must be in \[0, 1\], got 1.5"):
        from_dict(GroundingConfig, {"object_view_prob": 1.5}, "grounding")
