"""``finevln diagnose``: in the command table, its bad input is one line or a parser error (the
diagnosis itself on a trained run: tests/cli/test_demo.py; its parts: tests/eval/test_diagnose*.py)."""

from __future__ import annotations

import pytest

from finevln.cli import COMMANDS, SUMMARIES, main


def test_diagnose_is_a_command_with_a_one_line_summary():
    assert COMMANDS["diagnose"] == "finevln.cli.diagnose" and "\n" not in SUMMARIES["diagnose"]


def test_a_missing_run_is_one_line_naming_it(tmp_path, capsys):
    assert main(["diagnose", str(tmp_path / "nowhere")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("finevln diagnose: ") and "nowhere" in err[0]


def test_samples_below_one_are_refused_by_the_parser(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["diagnose", str(tmp_path), "--samples", "0"])
    assert info.value.code == 2 and "--samples" in capsys.readouterr().err
