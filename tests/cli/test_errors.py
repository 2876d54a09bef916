"""The CLI's one error handler: expected errors are one line naming the field / file and
exit 2, ``--debug`` or ``FINEVLN_DEBUG=1`` adds the traceback, a bug keeps its traceback;
and a second ``train`` on one run directory is refused naming the holder's pid."""

from __future__ import annotations

import errno
import os
import sys
from pathlib import Path

import pytest

from finevln.cli import main

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "experiments" / "tiny_discrete.yaml"


def _stderr_lines(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if line.strip()]


def test_grad_clip_error_names_grad_clip_not_weight_decay(tmp_path, capsys):
    assert main(["train", str(TINY), f"output_dir={tmp_path}", "train.grad_clip=-1"]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and "train.grad_clip" in err[0] and "weight_decay" not in err[0]


def test_show_on_a_missing_data_root_is_one_line_naming_the_file(tmp_path, capsys):
    assert main(["show", "--data", str(tmp_path / "nowhere")]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and err[0].startswith("finevln show: ") and str(tmp_path / "nowhere") in err[0]


def test_show_frames_out_of_range_is_refused_by_the_parser(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["show", "--data", str(tmp_path), "--frames", "0"])
    assert info.value.code == 2 and "--frames" in capsys.readouterr().err


def test_train_on_a_locked_run_is_refused_naming_the_pid(tmp_path, capsys):
    from finevln.core.config import apply_overrides, from_dict, load_yaml
    from finevln.core.locks import output_lock
    from finevln.train.config import ExperimentConfig

    cfg = from_dict(ExperimentConfig, apply_overrides(load_yaml(TINY), [f"output_dir={tmp_path}"]))
    with output_lock(cfg.run_dir(), "finevln train (test holder)"):
        assert main(["train", str(TINY), f"output_dir={tmp_path}"]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and f"pid {os.getpid()}" in err[0] and "--wait" in err[0]
    assert not (cfg.run_dir() / "metrics.csv").exists()  # nothing written by the refused run


def test_no_space_left_is_one_line_and_debug_shows_the_traceback(tmp_path, capsys, monkeypatch):
    import finevln.cli.show as show

    def full_disk(args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "frames.png"))

    monkeypatch.setattr(show, "run", full_disk)
    assert main(["show", "--data", str(tmp_path)]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and "frames.png" in err[0] and "No space left" in err[0]
    assert main(["show", "--data", str(tmp_path), "--debug"]) == 2
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("FINEVLN_DEBUG", "1")
    assert main(["show", "--data", str(tmp_path)]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    import finevln.cli.show as show

    def bug(args):
        raise TypeError("a programming error")

    monkeypatch.setattr(show, "run", bug)
    with pytest.raises(TypeError):
        main(["show", "--data", str(tmp_path)])


@pytest.mark.parametrize("argv", [["eval", "--expert", "--data", "d", "--limit", "-1"],
                                  ["eval", "--expert", "--data", "d", "--workers", "0"],
                                  ["eval", "--expert", "--data", "d", "--success-distance", "nan"],
                                  ["demo", "--eval-limit", "-2"], ["reproduce", "x", "--jobs", "0"],
                                  ["prepare", "--max-episodes", "-1"]])
def test_bad_numbers_are_refused_with_the_range(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    err = capsys.readouterr().err
    assert info.value.code == 2 and argv[-2] in err and (">= " in err or "> 0" in err)


def test_zero_means_no_limit_in_every_command():
    from finevln.cli import command_parser

    for name, flag in [("eval", "--limit"), ("demo", "--eval-limit"), ("reproduce", "--eval-limit"),
                       ("prepare", "--max-episodes")]:
        parser = command_parser(name)
        action = next(a for a in parser._actions if flag in a.option_strings)
        assert action.type("0") == 0 and "0 = all" in action.help, (name, flag)
