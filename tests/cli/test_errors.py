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


def test_train_on_a_full_disk_is_one_line_naming_the_checkpoint_file(tmp_path, capsys, monkeypatch):
    """The training state is written by safetensors, which reports a full disk as its own
    exception with the OS error in the text (as it does for real: see the next test)."""
    import safetensors
    import safetensors.torch

    real = safetensors.torch.save_file

    def save_on_a_full_disk(tensors, filename, metadata=None):
        if "state_rank" not in str(filename):
            return real(tensors, filename, metadata=metadata)
        with open(filename, "wb") as f:
            f.write(b"partial")
        raise safetensors.SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(safetensors.torch, "save_file", save_on_a_full_disk)
    assert main(["train", str(TINY), f"output_dir={tmp_path}", "train.steps=4"]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and "state_rank0.safetensors" in err[0] and "No space left on device" in err[0], err
    assert "free some space" in err[0] and ".tmp" not in err[0]
    assert not list(tmp_path.rglob("*.tmp"))  # the temporary file is gone


def test_a_library_writer_failing_on_a_full_disk_is_the_os_error_naming_the_file(tmp_path):
    """safetensors reports a failed write as its own exception with the OS error in the text."""
    import subprocess
    import sys

    script = f"""
import resource, signal
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
import torch
from safetensors.torch import save_file
from finevln.core.io import atomic_path
from finevln.core.state import save_state
for name in ("weights.safetensors", "state.safetensors"):
    try:
        if name.startswith("state"):
            save_state({str(tmp_path)!r} + "/" + name, {{"x": torch.zeros(100000), "step": 3}})
        else:
            with atomic_path({str(tmp_path)!r} + "/" + name) as tmp:
                save_file({{"x": torch.zeros(100000)}}, str(tmp))
    except OSError as e:
        print(name, e.errno, e.filename)
"""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == [f"weights.safetensors {errno.EFBIG} {tmp_path / 'weights.safetensors'}",
                                        f"state.safetensors {errno.EFBIG} {tmp_path / 'state.safetensors'}"]
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("port", ["70000", "0", "http"])
def test_serve_port_out_of_range_is_refused_by_the_parser(port, capsys):
    with pytest.raises(SystemExit) as info:
        main(["serve", "some_export", "--port", port])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "--port" in err and "1 to 65535" in err and "serving" not in err


@pytest.mark.parametrize("summary, expect", [
    ({"rows": []}, "expected a list of rows"),
    ([["fine", 100]], "row 0: expected an object"),
    ([{"row": "fine_100", "policy": "discrete", "budget": 100, "method": "fine", "seed": 0, "episodes": 20,
       "NE": 3.0, "OS": 0.5, "SPL": 0.3, "nDTW": 0.4}], "row 0 (fine_100): no SR"),
    ([{"policy": "discrete", "budget": 100, "method": "fine", "seed": 0, "episodes": 20,
       "NE": 3.0, "OS": 0.5, "SR": "high", "SPL": 0.3, "nDTW": 0.4}], "row 0: SR must be a number"),
])
def test_report_on_a_misshapen_summary_names_the_file_row_and_field(summary, expect, tmp_path, capsys):
    import json

    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert main(["report", str(tmp_path)]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and str(tmp_path / "summary.json") in err[0] and expect in err[0], err


def test_train_on_a_missing_data_root_exits_2_naming_it(tmp_path, capsys):
    nowhere = tmp_path / "nowhere"
    assert main(["train", str(TINY), f"output_dir={tmp_path / 'run'}", "data.source=demonstrations",
                 f"data.root={nowhere}"]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and err[0].startswith("finevln train: ") and str(nowhere) in err[0], err


def test_train_resuming_with_another_config_exits_2(tmp_path, capsys):
    assert main(["train", str(TINY), f"output_dir={tmp_path}", "train.steps=4"]) == 0
    capsys.readouterr()
    assert main(["train", str(TINY), f"output_dir={tmp_path}", "train.steps=4", "train.lr_lm=0.01"]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and "another config" in err[0] and "train.lr_lm" in err[0], err


def test_prepare_on_a_missing_data_root_exits_2_naming_it(tmp_path, capsys):
    nowhere = tmp_path / "nowhere"
    assert main(["prepare", "--data", str(nowhere), "--out", str(tmp_path / "store"), "--no-progress"]) == 2
    err = _stderr_lines(capsys)
    assert len(err) == 1 and err[0].startswith("finevln prepare: ") and str(nowhere) in err[0], err
