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
