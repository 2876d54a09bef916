"""Configs: frozen dataclasses, one per component next to its code, composed into one
experiment config loaded from YAML with dotted command-line overrides
(``train.lr_lm=1e-4 fine.num_slots=2``).

A field says in its type what it accepts, and the loader (``from_dict``) checks it once, for the
whole tree: ``typing.Literal[...]`` for a choice, ``Annotated[int, Range(ge=1)]`` (or the aliases
``PosInt``, ``NonNegInt``, ``PosFloat``, ``NonNegFloat``, ``Fraction``) for a number's range,
``Annotated[str, OneOf(TABLE, "detectors")]`` for a key of a plug-in table, ``Pattern`` for a
string's form, ``NonEmpty()`` for a list, a fixed-length ``tuple[float, float]`` for a pair. A
check across fields that no type expresses is a ``Rule`` in the class's ``RULES``. Every refusal
is one line naming the dotted field and what to fix; unknown fields are refused with the list of
known ones (and, for a field in the class's ``RENAMED``, what replaced it). A config built in code
(``FineConfig(num_slots=2)``, ``dataclasses.replace``) is not checked.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import re
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Callable, Mapping, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value that cannot be used; the message says which field and what to fix."""


@dataclasses.dataclass(frozen=True)
class Range:
    """The bounds of a number field: ``Annotated[float, Range(ge=0, le=1)]``; ``hint`` says what
    an edge value means (``"0 = off"``) and goes into the message."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    hint: str = ""

    def problem(self, value: Any) -> str | None:
        ok = ((self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
              and (self.le is None or value <= self.le) and (self.lt is None or value < self.lt))
        if ok:
            return None
        low = self.ge if self.ge is not None else self.gt
        high = self.le if self.le is not None else self.lt
        if low is not None and high is not None:
            bound = f"in {'[' if self.ge is not None else '('}{low:g}, {high:g}{']' if self.le is not None else ')'}"
        elif low is not None:
            bound = f"{'>=' if self.ge is not None else '>'} {low:g}"
        else:
            bound = f"{'<=' if self.le is not None else '<'} {high:g}"
        return f"must be {bound}{f' ({self.hint})' if self.hint else ''}, got {value!r}"


@dataclasses.dataclass(frozen=True)
class OneOf:
    """A name that must be a key of a plug-in table: ``Annotated[str, OneOf(DETECTORS, "detectors")]``.
    ``table`` is the mapping (or sequence) itself, or ``"module:NAME"`` for one that the config's
    module cannot import (a table that imports the config); ``extra`` are accepted besides."""

    table: Any
    what: str = "values"
    extra: tuple[str, ...] = ()

    def problem(self, value: Any) -> str | None:
        table = self.table
        if isinstance(table, str):
            module, _, name = table.partition(":")
            table = getattr(importlib.import_module(module), name)
        known = [*table, *self.extra]
        return None if value in known else f"{value!r} is unknown; known {self.what}: {', '.join(sorted(known))}"


@dataclasses.dataclass(frozen=True)
class Pattern:
    """A string field that must match a regular expression: ``Annotated[str, Pattern(r"cpu|cuda(:\\d+)?",
    "cpu, cuda or cuda:N")]``; ``what`` says what matches."""

    regex: str
    what: str

    def problem(self, value: Any) -> str | None:
        return None if re.fullmatch(self.regex, str(value)) else f"{value!r}: use {self.what}"


@dataclasses.dataclass(frozen=True)
class NonEmpty:
    """A list or tuple field that needs at least one item: ``Annotated[tuple[str, ...], NonEmpty()]``."""

    def problem(self, value: Any) -> str | None:
        return None if len(value) else "must not be empty"


@dataclasses.dataclass(frozen=True)
class Hint:
    """Advice added to any refusal of the field it annotates: ``Annotated[Literal["gt"], Hint("...")]``."""

    text: str

    def problem(self, value: Any) -> str | None:
        return None


@dataclasses.dataclass(frozen=True)
class Rule:
    """A check across fields of one config section that types cannot express: ``ok(section)``
    must hold, else the loader refuses ``<section>.<field>: <message>``. ``message`` is formatted
    with the section's fields (``"{width} is not divisible by heads={heads}"``) or is a function
    of the section; ``field`` may be dotted into a subsection (``"grounding.cotrain_weight"``)."""

    field: str
    ok: Callable[[Any], bool]
    message: str | Callable[[Any], str]

    def problem(self, section: Any) -> str | None:
        if self.ok(section):
            return None
        if callable(self.message):
            return self.message(section)
        return self.message.format(**{f.name: getattr(section, f.name) for f in dataclasses.fields(section)})


PosInt = Annotated[int, Range(ge=1)]
NonNegInt = Annotated[int, Range(ge=0)]
PosFloat = Annotated[float, Range(gt=0)]
NonNegFloat = Annotated[float, Range(ge=0)]
Fraction = Annotated[float, Range(ge=0, le=1)]  # a probability or a share, in [0, 1]


def differing_fields(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``"field: OLD there, NEW now"`` for every dotted field whose value differs."""
    out = []
    for key in sorted(set(old) | set(new), key=str):
        a, b = old.get(key, "<unset>"), new.get(key, "<unset>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out += differing_fields(a, b, name + ".")
        elif a != b:
            out.append(f"{name}: {a!r} there, {b!r} now")
    return out


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _strip(tp: Any) -> tuple[Any, tuple[Any, ...]]:
    """(the type under ``Annotated``, its markers)."""
    if typing.get_origin(tp) is Annotated:
        return tp.__origin__, tp.__metadata__
    return tp, ()


def _tuple_items(tp: Any, n: int) -> list[Any] | None:
    """The item type of each of ``n`` items of a ``tuple[...]`` / ``list[...]`` type; None if a
    fixed-length tuple type has another length."""
    args = typing.get_args(tp)
    if not args:
        return [Any] * n
    if typing.get_origin(tp) is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        return list(args) if len(args) == n else None
    return [args[0]] * n


def _coerce(value: Any, tp: Any, where: str) -> Any:
    tp, _ = _strip(tp)
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, args[0], where) if len(args) == 1 else value
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return _build(tp, value, where)
    if origin in (tuple, list):
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        value = list(value)
        items = _tuple_items(tp, len(value))
        if items is None:
            raise ConfigError(f"{where}: expected {len(typing.get_args(tp))} values, got {value!r}")
        out = [_coerce(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, items))]
        return tuple(out) if origin is tuple else out
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if tp is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if tp is str:
        return str(value)
    return value


def _build(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    """``cls`` from a mapping, values coerced to the field types, not yet checked."""
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        renamed = getattr(cls, "RENAMED", {})
        moved = "".join(f"; {prefix}{u} is now {renamed[u]}" for u in unknown if u in renamed)
        raise ConfigError(
            f"unknown field(s) {', '.join(prefix + u for u in unknown)} in {cls.__name__}{moved}; "
            f"known fields: {', '.join(sorted(fields))}"
        )
    kwargs = {name: _coerce(value, hints[name], f"{where}.{name}" if where else name) for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from e


def _check_value(value: Any, tp: Any, where: str) -> None:
    tp, markers = _strip(tp)
    hints = "".join(f" ({m.text})" for m in markers if isinstance(m, Hint))
    problem = _type_problem(value, tp, where)
    for marker in markers:
        if problem is None and value is not None:
            problem = marker.problem(value)
    if problem is not None:
        raise ConfigError(f"{where}: {problem}{hints}")


def _type_problem(value: Any, tp: Any, where: str) -> str | None:
    """What is wrong with ``value`` for its (stripped) type; nested values raise themselves."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is not None and len(args) == 1:
            _check_value(value, args[0], where)
        return None
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        return None if value in allowed else f"{value!r} is not one of {list(allowed)}"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        check(value, where)
        return None
    if origin in (tuple, list) and isinstance(value, (tuple, list)):
        items = _tuple_items(tp, len(value))
        if items is None:
            return f"must list {len(typing.get_args(tp))} values, got {list(value)}"
        for i, (v, t) in enumerate(zip(value, items)):
            _check_value(v, t, f"{where}[{i}]")
    return None


def check(cfg: Any, where: str = "") -> None:
    """Check every field of the config tree ``cfg`` against its type (choices, ranges, tables),
    subsections first, then the section's own ``RULES``; the first problem raises ``ConfigError``
    naming the dotted field."""
    hints = _hints(type(cfg))
    prefix = f"{where}." if where else ""
    for f in dataclasses.fields(cfg):
        _check_value(getattr(cfg, f.name), hints[f.name], prefix + f.name)
    for rule in getattr(type(cfg), "RULES", ()):
        problem = rule.problem(cfg)
        if problem is not None:
            raise ConfigError(f"{prefix}{rule.field}: {problem}")


def from_dict(cls: type[T], data: Mapping[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from a mapping and check it (``check``); unknown keys raise with
    the known ones listed (and, for a field in the class's ``RENAMED``, what replaced it)."""
    if not _is_dataclass_type(cls):
        raise TypeError(f"{cls} is not a dataclass")
    cfg = _build(cls, data, where)
    check(cfg, where)
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain dict (tuples become lists) for YAML/JSON."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(cfg)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (["a", "b", "c"], value parsed as YAML scalar)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.field=value")
    key, raw = text.split("=", 1)
    return key.strip().split("."), yaml.safe_load(raw) if raw.strip() else ""


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply dotted overrides to a nested dict (copied)."""
    import copy

    out = copy.deepcopy(data)
    for text in overrides:
        keys, value = parse_override(text)
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {text!r}: {k} is not a section")
        node[keys[-1]] = value
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: config file does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    base = data.pop("base", None)
    if base is not None:  # `base: other.yaml` composes configs; this file's keys win
        parent = load_yaml((path.parent / base).resolve())
        data = deep_merge(parent, data)
    return data


def deep_merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """``a`` updated by ``b``, nested dicts merged key by key (``b`` wins), neither changed."""
    out = dict(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def dict_differences(saved: Any, now: Any, ignore: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys whose values differ between two nested dicts (a saved record and the current
    one), as "key: checkpoint A, now B" lines; keys in ``ignore`` are skipped."""
    out: list[str] = []

    def walk(a: Any, b: Any, prefix: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                walk(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else k)
        elif a != b and prefix not in ignore:
            out.append(f"{prefix}: checkpoint {a!r}, now {b!r}")

    walk(saved, now, "")
    return out


def config_hash(cfg: Any) -> str:
    import hashlib
    import json

    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True).encode()).hexdigest()[:16]


def run_key(cfg: Any) -> str:
    """The hash a run directory is named by: ``config_hash`` of the resolved experiment config
    (whose ``schema`` field changes when the scheme does, so no old key is ever reused)."""
    return config_hash(cfg)
