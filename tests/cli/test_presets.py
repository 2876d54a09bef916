"""One presets table behind every ``--preset``: each README command that passes a preset
parses, and generate, demo and reproduce offer the same names, the generator's table."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from finevln.cli import command_parser
from finevln.envs.miniworld.generate import DEFAULT_PRESET, PRESETS

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_preset_commands() -> list[str]:
    """Every ``finevln COMMAND ... --preset X ...`` in the README (code blocks and inline)."""
    text = README.read_text()
    found = re.findall(r"finevln [a-z-]+[^`\n#]*--preset[^`\n#]*", text)
    return [c.strip().rstrip(".,)") for c in found]


def test_readme_has_preset_commands():
    cmds = readme_preset_commands()
    assert any("generate" in c for c in cmds) and any("demo" in c for c in cmds)


@pytest.mark.parametrize("command", readme_preset_commands())
def test_each_readme_preset_parses(command):
    words = [w for w in shlex.split(command) if w != "..."]
    name, argv = words[1], words[2:]
    args = command_parser(name).parse_intermixed_args(argv)
    assert args.preset in PRESETS


@pytest.mark.parametrize("name", ["generate", "demo", "reproduce", "train-world-model"])
def test_every_command_offers_the_one_table(name):
    parser = command_parser(name)
    action = next(a for a in parser._actions if "--preset" in a.option_strings)
    assert list(action.choices) == list(PRESETS) and action.default == DEFAULT_PRESET == "embedded"
