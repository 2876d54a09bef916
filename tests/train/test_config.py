"""The experiment config as a run records it: paths absolute, so the run folder works from any
directory (a run made with relative paths is evaluated, exported or resumed from elsewhere)."""

import json

from finevln.core.config import to_dict
from finevln.train.checkpoint import latest_checkpoint
from finevln.train.config import config_differences, load_experiment, with_absolute_paths
from finevln.train.loop import train

from train_helpers import TINY

RELATIVE = ["output_dir=runs/rel", "data.root=data/embedded", "data.store=store/prepared", "train.steps=4"]


def test_a_run_records_its_paths_absolute(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = train(load_experiment(TINY, RELATIVE))
    saved = json.loads((latest_checkpoint(tmp_path / "runs" / "rel") / "config.json").read_text())
    assert saved["data"]["root"] == str(tmp_path / "data" / "embedded")
    assert saved["data"]["store"] == str(tmp_path / "store" / "prepared")
    assert saved["output_dir"] == str(tmp_path / "runs" / "rel")
    assert saved["data"]["vision_tower"] == "" and saved["grounding"]["checkpoint"] == ""  # "" = derived, kept
    assert result.run_dir == tmp_path / "runs" / "rel"
    monkeypatch.chdir(tmp_path / "runs")  # elsewhere, the recorded config still names the same data
    assert with_absolute_paths(load_experiment(None, data=saved)).data.root == saved["data"]["root"]


def test_a_run_that_recorded_relative_paths_resumes_from_where_it_was_started(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = load_experiment(TINY, RELATIVE)
    train(cfg)
    ckpt = latest_checkpoint(tmp_path / "runs" / "rel")
    older = to_dict(cfg)  # as finevln recorded it before paths were made absolute
    (ckpt / "config.json").write_text(json.dumps(older))
    assert config_differences(older, with_absolute_paths(cfg)) == []
    assert train(load_experiment(TINY, RELATIVE)).steps == 4  # the same config: found finished, not refused


def test_a_run_made_before_the_config_re_key_is_refused_by_name(tmp_path, capsys):
    """A run directory of config schema 1 (no ``schema`` field, the fields of before, e.g.
    ``fine.enabled``) is keyed and laid out by the old scheme: resuming, evaluating or loading it
    is refused with one line naming its checkpoint and the re-key, never read as today's."""
    import re

    import pytest

    from finevln.cli import main
    from finevln.core.config import ConfigError
    from finevln.eval.agent import load_checkpoint_policy
    from finevln.train.config import CONFIG_SCHEMA

    cfg = load_experiment(TINY, [f"output_dir={tmp_path / 'run'}", "train.steps=2"])
    train(cfg)
    ckpt = latest_checkpoint(tmp_path / "run")
    saved = json.loads((ckpt / "config.json").read_text())
    assert saved["schema"] == CONFIG_SCHEMA
    old = {k: v for k, v in saved.items() if k != "schema"}
    old["fine"] = {**{k: v for k, v in old["fine"].items() if k not in ("method", "location_cue")}, "enabled": True}
    (ckpt / "config.json").write_text(json.dumps(old))
    message = f"{ckpt}: made before the config re-key (schema 1"
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_checkpoint_policy(ckpt)
    with pytest.raises(ConfigError, match=re.escape(message)):
        train(load_experiment(TINY, [f"output_dir={tmp_path / 'run'}", "train.steps=3"]))
    assert main(["eval", str(tmp_path / "run"), "--split", "val_seen"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and message in err[0] and "finevln report" in err[0]
