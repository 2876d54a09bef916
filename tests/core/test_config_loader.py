"""The config loader: what a field accepts is its type (choices, ranges, plug-in tables, lengths)
plus a class's cross-field ``RULES``, all checked once by ``from_dict`` with one line naming the
dotted field; no config class validates itself."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Annotated, ClassVar, Literal

import pytest

from finevln.core.config import (ConfigError, Fraction, Hint, NonEmpty, OneOf, Pattern, PosInt, Range, Rule, check,
                                 from_dict)

TABLE = {"alpha": object, "beta": object}


@dataclass(frozen=True)
class Inner:
    kind: Annotated[str, OneOf(TABLE, "kinds", extra=("none",))] = "alpha"
    pair: tuple[Fraction, Fraction] = (0.1, 0.2)
    names: Annotated[tuple[Literal["a", "b"], ...], NonEmpty()] = ("a",)


@dataclass(frozen=True)
class Outer:
    steps: Annotated[int, Range(ge=0, hint="0 = off")] = 0
    width: PosInt = 8
    heads: PosInt = 2
    mode: Annotated[Literal["x", "y"], Hint("y needs a GPU")] = "x"
    device: Annotated[str, Pattern(r"cpu|cuda(:\d+)?", "cpu, cuda or cuda:N")] = "cpu"
    inner: Inner = field(default_factory=Inner)

    RENAMED: ClassVar[dict[str, str]] = {"enabled": "outer.mode"}
    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("width", lambda c: c.width % c.heads == 0, "{width} is not divisible by heads={heads}"),
        Rule("inner.kind", lambda c: c.mode == "x" or c.inner.kind != "none", lambda c: f"none needs mode=x, not {c.mode}"),
    )


@pytest.mark.parametrize("data, message", [
    ({"steps": -1}, "outer.steps: must be >= 0 (0 = off), got -1"),
    ({"width": 0}, "outer.width: must be >= 1, got 0"),
    ({"mode": "z"}, "outer.mode: 'z' is not one of ['x', 'y'] (y needs a GPU)"),
    ({"device": "gpu"}, "outer.device: 'gpu': use cpu, cuda or cuda:N"),
    ({"inner": {"kind": "gamma"}}, "outer.inner.kind: 'gamma' is unknown; known kinds: alpha, beta, none"),
    ({"inner": {"pair": [0.5]}}, "outer.inner.pair: expected 2 values, got [0.5]"),
    ({"inner": {"pair": [0.5, 1.5]}}, "outer.inner.pair[1]: must be in [0, 1], got 1.5"),
    ({"inner": {"names": []}}, "outer.inner.names: must not be empty"),
    ({"inner": {"names": ["a", "c"]}}, "outer.inner.names[1]: 'c' is not one of ['a', 'b']"),
    ({"width": 6, "heads": 4}, "outer.width: 6 is not divisible by heads=4"),
    ({"mode": "y", "inner": {"kind": "none"}}, "outer.inner.kind: none needs mode=x, not y"),
    ({"enabled": True}, "unknown field(s) outer.enabled in Outer; outer.enabled is now outer.mode; known fields:"),
])
def test_the_loader_refuses_one_line_naming_the_field(data, message):
    with pytest.raises(ConfigError) as e:
        from_dict(Outer, data, "outer")
    assert str(e.value).startswith(message) and "\n" not in str(e.value)


def test_values_are_coerced_and_defaults_are_checked_too():
    cfg = from_dict(Outer, {"steps": "3", "inner": {"pair": ["0.25", 1], "kind": "none"}})
    assert cfg.steps == 3 and cfg.inner.pair == (0.25, 1.0) and cfg.inner.kind == "none"

    @dataclass(frozen=True)
    class BadDefault:
        n: PosInt = 0

    with pytest.raises(ConfigError, match="n: must be >= 1, got 0"):
        from_dict(BadDefault, {})
    check(Outer())  # a config built in code is checked only when asked (from_dict always asks)
    with pytest.raises(ConfigError, match="outer.width: 6 is not divisible"):
        check(Outer(width=6, heads=4), "outer")


def test_no_config_validates_itself_and_every_default_passes_the_loader():
    """Every config class the loader reads is plain data: no ``__post_init__``, its checks are in
    its types and ``RULES``; the defaults pass."""
    from finevln.encoders.text import TextEncoderConfig
    from finevln.encoders.vision.pretrain import PretrainConfig
    from finevln.encoders.vision.tower import VisionTowerConfig
    from finevln.envs.habitat.config import HabitatTaskConfig
    from finevln.envs.miniworld.env import EnvConfig
    from finevln.envs.miniworld.generate import GenerateConfig
    from finevln.prepare.geometry import DepthGeometryConfig
    from finevln.prepare.pipeline import PrepareConfig
    from finevln.train.config import ExperimentConfig
    from finevln.worldmodels.learned.train import WorldModelTrainConfig

    roots = (ExperimentConfig, PrepareConfig, GenerateConfig, WorldModelTrainConfig, VisionTowerConfig, PretrainConfig,
             TextEncoderConfig, HabitatTaskConfig, EnvConfig, DepthGeometryConfig)
    seen: set[type] = set()

    def walk(cls: type) -> None:
        if cls in seen:
            return
        seen.add(cls)
        assert "__post_init__" not in vars(cls), f"{cls.__name__} validates itself; declare the check in its types"
        for f in dataclasses.fields(cls):
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            if dataclasses.is_dataclass(default):
                walk(type(default))

    for root in roots:
        walk(root)
        from_dict(root, {})
    assert len(seen) >= 28
