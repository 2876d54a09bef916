"""``finevln eval``'s options say what the code does."""

from finevln.cli import command_parser


def _help(command: str, flag: str) -> str:
    return " ".join(next(a for a in command_parser(command)._actions if flag in a.option_strings).help.split())


def test_detector_at_inference_help_follows_the_compiled_paper():
    for command in ("eval", "serve"):
        text = _help(command, "--detector-at-inference")
        assert "discards the detector" not in text and "default is the learned no-box token" not in text, command
        assert "every observation" in text and "no-detector variant" in text, command


def test_step_limit_and_success_distance_help_name_where_the_defaults_come_from():
    assert "dataset.json" in _help("eval", "--max-steps") and "dataset.json" in _help("eval", "--success-distance")
