import csv
import json

import pytest
import torch

from finevln.core.config import ConfigError
from finevln.train.checkpoint import latest_checkpoint
from finevln.train.config import load_experiment
from finevln.train.config import SyntheticDataConfig
from finevln.train.sources.base import SyntheticDataset, collate_samples
from finevln.train.loop import BatchStream, NonFiniteLossError, lr_factor, train
from finevln.train.distributed import DistInfo

from train_helpers import TINY


def tiny(tmp_path, *overrides):
    return load_experiment(TINY, [f"output_dir={tmp_path}", *overrides])


def rows(path):
    return list(csv.DictReader(open(path)))


def test_tiny_run_logs_checkpoints_and_resumes_to_the_same_end(tmp_path):
    cfg = tiny(tmp_path / "a")
    result = train(cfg, resume=False)
    assert result.steps == 12 and result.checkpoint.name == "step_00000012"
    log = rows(tmp_path / "a" / "metrics.csv")
    assert [int(r["step"]) for r in log] == list(range(1, 13))
    for key in ("loss", "L_action", "L_exp", "L_imp", "w_a", "w_e", "w_i", "lr_lm", "phase", "grad_norm"):
        assert key in log[0]
    assert [float(r["w_a"]) for r in log[:6]] == [0.3] * 6 and float(log[6]["w_a"]) == 1.0  # two phases
    run = json.loads((tmp_path / "a" / "run.json").read_text())
    assert run["total_steps"] == 12 and run["config"]["train"]["steps"] == 12
    meta = json.loads((result.checkpoint / "meta.json").read_text())
    assert meta["step"] == 12 and meta["git_sha"] and meta["dims"]["feature_dim"] == 16
    assert (tmp_path / "a" / "tb").is_dir() and (tmp_path / "a" / "eval.csv").is_file()
    # two checkpoints kept; a second call finds the finished run and does no more steps
    assert sorted(p.name for p in (tmp_path / "a" / "checkpoints").glob("step_*")) == ["step_00000008", "step_00000012"]
    again = train(cfg)
    assert again.steps == 12 and len(rows(tmp_path / "a" / "metrics.csv")) == 12


def test_resume_from_a_middle_checkpoint_gives_identical_losses(tmp_path):
    """In-process version of the SIGKILL test: drop the last checkpoint and the log rows after the
    earlier one, resume, and compare every logged value except throughput."""
    cfg = tiny(tmp_path / "r", "backbone.name=continuous")
    train(cfg, resume=False)
    full = rows(tmp_path / "r" / "metrics.csv")
    import shutil

    shutil.rmtree(tmp_path / "r" / "checkpoints" / "step_00000012")
    (tmp_path / "r" / "checkpoints" / "latest.json").write_text(json.dumps({"step": 8, "path": "step_00000008"}))
    train(cfg)
    resumed = rows(tmp_path / "r" / "metrics.csv")
    assert len(resumed) == 12
    for a, b in zip(full, resumed):
        assert {k: v for k, v in a.items() if k != "samples_per_s"} == {k: v for k, v in b.items() if k != "samples_per_s"}


def test_checkpoint_from_another_config_is_refused(tmp_path):
    train(tiny(tmp_path, "train.steps=4"), resume=False)
    with pytest.raises(ConfigError, match=r"another config.*backbone.vlm.hidden_size"):
        train(tiny(tmp_path, "train.steps=4", "backbone.vlm.hidden_size=64"))
    train(tiny(tmp_path, "train.steps=4", "train.log_every=2"))  # logging-only changes may differ


class NaNAt:
    """A data source whose sample ``bad`` carries a NaN feature."""

    def __init__(self, inner, bad):
        self.inner, self.bad, self.dims = inner, bad, inner.dims

    def __len__(self):
        return len(self.inner)

    def __getitem__(self, i):
        s = self.inner[i]
        if i == self.bad:
            s = dict(s)
            s["current_features"] = s["current_features"].clone()
            s["current_features"][0, 0] = float("nan")
        return s

    def action_counts(self):
        return self.inner.action_counts()


def test_nan_guard_names_step_and_term_and_keeps_last_checkpoint(tmp_path):
    cfg = tiny(tmp_path, "train.steps=40", "train.ckpt_every=2")
    inner = SyntheticDataset(cfg.data.synthetic, num_slots=2, history_frames=2, chunk=1)
    # the sample that the sampler puts into the 6th global batch (steps are logged 1-based)
    order = list(BatchStream(inner, 8, DistInfo(0, 1, 0, torch.device("cpu")), seed=0).sampler)
    bad = order[5 * 8 + 3]
    with pytest.raises(NonFiniteLossError, match=r"step 6: non-finite loss \(L_action = nan"):
        train(cfg, resume=False, datasets=(NaNAt(inner, bad), None))
    assert latest_checkpoint(tmp_path).name == "step_00000004"  # the last good one, untouched
    assert int(rows(tmp_path / "metrics.csv")[-1]["step"]) == 5


def test_lr_schedule_warms_up_then_decays():
    values = [lr_factor(s, 100, 10, 0.1) for s in range(100)]
    assert values[0] == pytest.approx(0.1) and values[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(values[9:], values[10:]))
    assert values[-1] == pytest.approx(0.1, abs=1e-3)


def test_data_shapes_disagreeing_with_the_config_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="history frames"):
        cfg = tiny(tmp_path)
        inner = SyntheticDataset(cfg.data.synthetic, num_slots=2, history_frames=3, chunk=1)
        train(cfg, resume=False, datasets=(inner, None))
    with pytest.raises(ConfigError, match="known data sources"):
        tiny(tmp_path, "data.source=lmdb")
    with pytest.raises(ConfigError, match="lr_vision"):
        tiny(tmp_path, "train.lr_vision=-1")
    # the embedded policies have no trainable vision encoder: a vision rate is refused when the
    # optimiser is built from the backbone's own parameter groups
    with pytest.raises(ConfigError, match="lr_vision=1e-05: the discrete backbone has no trainable vision encoder"):
        train(tiny(tmp_path, "train.lr_vision=1e-5"), resume=False)


def test_synthetic_samples_collate_into_a_navbatch():
    ds = SyntheticDataset(SyntheticDataConfig(num_episodes=3, episode_length=6, feature_dim=8, grid=2, text_dim=8),
                          num_slots=2, history_frames=2, chunk=3)
    batch = collate_samples([ds[i] for i in range(5)])
    assert batch.history_features.shape == (5, 2, 4, 8) and batch.fine.future_semantic.shape == (5, 2, 4, 8)
    assert batch.history_mask[0].tolist() == [False, False] and batch.history_mask[2].tolist() == [True, True]
    assert batch.action_chunk[:, 0].tolist() == batch.action.tolist()
    assert batch.stop.tolist() == [0, 0, 0, 0, 0] and ds[5]["stop"] == 1 and ds[5]["action"] == 0


def test_capacity_matched_control_attaches_tokens_without_aux_losses(tmp_path):
    control = train(tiny(tmp_path / "c", "fine.method=control"), resume=False)
    full = train(tiny(tmp_path / "f", "fine.method=fine"), resume=False)
    log_c, log_f = rows(tmp_path / "c" / "metrics.csv"), rows(tmp_path / "f" / "metrics.csv")
    assert all(float(r["w_e"]) == float(r["w_i"]) == 0.0 == float(r["L_exp"]) == float(r["L_imp"]) for r in log_c)
    assert float(log_f[0]["w_e"]) == 1.0 and float(log_f[0]["L_exp"]) > 0 and float(log_f[0]["L_imp"]) > 0
    meta = json.loads((control.checkpoint / "meta.json").read_text())
    assert meta["fine_method"] == "control"
    from safetensors.torch import load_file

    keys_c = set(load_file(str(control.checkpoint / "model.safetensors")))
    keys_f = set(load_file(str(full.checkpoint / "model.safetensors")))
    # same tokens (slots, OAE, QPool) and head readout; only the training-only heads differ
    assert {k for k in keys_c if k.startswith("fine.core.")} == {k for k in keys_f if k.startswith("fine.core.")}
    assert any(k.startswith("backbone.fine_readout.") for k in keys_c)
    assert any(k.startswith("fine.sgad.") for k in keys_f) and not any(k.startswith("fine.sgad.") for k in keys_c)


def test_gradient_balance_measures_scales_and_clips_per_group(tmp_path):
    """gn_* are the weighted terms' gradient norms into the backbone; the aux gradient scale
    keeps L_exp + L_imp's share at most fine.aux_grad_ratio x the action's; per-group clipping
    reports the training-only heads' norm separately."""
    import torch

    from finevln.fine.module import scale_gradient

    x = torch.ones(3, requires_grad=True)
    (scale_gradient(x, 0.25) * torch.tensor([1.0, 2.0, 3.0])).sum().backward()
    assert x.grad.tolist() == [0.25, 0.5, 0.75]

    train(tiny(tmp_path / "b", "fine.method=fine", "train.grad_norm_every=1", "fine.aux_grad_ratio=0.5"), resume=False)
    log = rows(tmp_path / "b" / "metrics.csv")
    measured = [r for r in log if r.get("gn_action")]
    assert len(measured) == len(log) == 12  # measured (and logged) every step
    for r in measured:
        a, e, i, s = (float(r[k]) for k in ("gn_action", "gn_exp", "gn_imp", "aux_grad_scale"))
        assert a > 0 and e > 0 and i > 0 and 0 < s <= 1.0
        assert s == pytest.approx(min(1.0, 0.5 * a / (e + i)), rel=1e-5)
        assert float(r["grad_norm_heads"]) > 0
    # off: no scaling, one global clip, no extra columns
    train(tiny(tmp_path / "o", "fine.method=fine", "train.grad_norm_every=0", "train.grad_clip_mode=global"),
          resume=False)
    assert not any(k.startswith("gn_") or k == "grad_norm_heads" for k in rows(tmp_path / "o" / "metrics.csv")[0])


def test_the_runs_env_section_is_evals_default(tmp_path):
    from finevln.cli.eval import run_env
    from finevln.core.config import ConfigError

    result = train(tiny(tmp_path / "h", "env.name=habitat"), resume=False)
    assert run_env(str(result.run_dir)) == "habitat"
    assert run_env(str(tmp_path / "missing")) == "miniworld" and run_env(None) == "miniworld"
    with pytest.raises(ConfigError, match="known environments: habitat, miniworld"):
        tiny(tmp_path / "x", "env.name=gibson")


def test_cpu_optimizer_is_the_multi_tensor_adamw_with_the_per_tensor_arithmetic(tmp_path):
    """On CPU build_optimizer uses AdamW's foreach update (less Python overhead per parameter);
    five steps of it leave every parameter bit-identical to the per-tensor loop."""
    import copy

    from finevln.train.loop import build_optimizer, make_policy

    cfg = tiny(tmp_path)
    ds = SyntheticDataset(cfg.data.synthetic, num_slots=cfg.fine.num_slots, history_frames=cfg.backbone.vlm.history_frames,
                          chunk=cfg.chunk)
    torch.manual_seed(0)
    model = make_policy(cfg, ds.dims)
    twin = copy.deepcopy(model)
    opt = build_optimizer(model, cfg, torch.device("cpu"))
    assert opt.defaults["foreach"] is True and not opt.defaults["fused"]
    loop = torch.optim.AdamW([{**g, "params": [dict(twin.named_parameters())[n] for n, p in model.named_parameters()
                                               if any(p is q for q in g["params"])]} for g in opt.param_groups],
                             foreach=False)
    batch = collate_samples([ds[i] for i in range(4)])
    for _ in range(5):
        for m, o in ((model, opt), (twin, loop)):
            o.zero_grad()
            out = m(batch, phase=1)
            (out.action_loss + out.aux["exp"] + out.aux["imp"]).backward()
            o.step()
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), twin.parameters()))


def test_a_resume_under_other_code_is_said_and_recorded(tmp_path, capsys):
    """The run key has no code version: a half-trained run resumed at another commit goes on
    (the fix may be the point of the resume) but says so on stderr and in run.json."""
    cfg = tiny(tmp_path / "c")
    train(cfg, resume=False)
    import shutil

    shutil.rmtree(latest_checkpoint(tmp_path / "c"))  # back to step 8, "written at another commit"
    (tmp_path / "c" / "checkpoints" / "latest.json").write_text(json.dumps({"step": 8, "path": "step_00000008"}))
    ckpt8 = tmp_path / "c" / "checkpoints" / "step_00000008"
    meta8 = json.loads((ckpt8 / "meta.json").read_text())
    (ckpt8 / "meta.json").write_text(json.dumps({**meta8, "git_sha": "0" * 40}))
    capsys.readouterr()
    assert train(cfg).steps == 12
    err = capsys.readouterr().err
    if meta8["git_sha"] == "unknown":  # no git here: nothing to compare
        assert "other code" not in err
        return
    assert "under other code than its checkpoint's (checkpoint " + "0" * 40 in err
    run = json.loads((tmp_path / "c" / "run.json").read_text())
    assert run["resumed_from"] == 8 and run["resumed_under_other_code"]["checkpoint_git_sha"] == "0" * 40
    # a finished run trains no more: nothing to say, even if its last checkpoint is from other code
    last = latest_checkpoint(tmp_path / "c")
    meta12 = json.loads((last / "meta.json").read_text())
    (last / "meta.json").write_text(json.dumps({**meta12, "git_sha": "0" * 40}))
    capsys.readouterr()
    assert train(cfg).steps == 12 and "other code" not in capsys.readouterr().err
    assert json.loads((tmp_path / "c" / "run.json").read_text())["resumed_under_other_code"] == run["resumed_under_other_code"]
    # the same code: nothing said
    train(tiny(tmp_path / "d"), resume=False)
    capsys.readouterr()
    train(tiny(tmp_path / "d"))
    assert "other code" not in capsys.readouterr().err


def test_a_checkpoint_from_before_a_new_config_field_resumes(tmp_path):
    """A field added to finevln after a checkpoint was written counts at its default when the
    run resumes; a value it was trained with that changed is still refused."""
    from finevln.train.config import config_differences

    cfg = tiny(tmp_path / "n")
    train(cfg, resume=False)
    ckpt = latest_checkpoint(tmp_path / "n")
    saved = json.loads((ckpt / "config.json").read_text())
    del saved["grounding"]["object_view_prob"]  # as written before the field existed
    assert config_differences(saved, cfg) == []
    saved["fine"]["temperature"] = 0.5
    assert any(d.startswith("fine.temperature") for d in config_differences(saved, cfg))
