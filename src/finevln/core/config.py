"""Configs: frozen dataclasses, one per component next to its code, composed into one
experiment config loaded from YAML with dotted command-line overrides
(``train.lr_lm=1e-4 fine.num_slots=2``).

``from_dict`` rejects unknown fields with the list of known ones, and every component
validates itself in ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value that cannot be used; the message says which field and what to fix."""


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


def _coerce(value: Any, tp: Any, where: str) -> Any:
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
        return from_dict(tp, value, where)
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not one of {list(allowed)}")
        return value
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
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


def from_dict(cls: type[T], data: Mapping[str, Any], where: str = "") -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys raise with the known ones listed."""
    if not _is_dataclass_type(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = f"{where}." if where else ""
        raise ConfigError(
            f"unknown field(s) {', '.join(prefix + u for u in unknown)} in {cls.__name__}; "
            f"known fields: {', '.join(sorted(fields))}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from e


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


# Experiment-config fields added after run keys were in use, each with the value that does what
# the runs keyed before the field existed did, in the order they were added. ``run_key`` leaves a
# field out while it holds that value, so adding an option (off by default) does not give every
# finished run a new key and orphan it (results/PROTOCOL.md). Add a field
# here, at the end, only with a default that changes nothing a run computes.
KEY_NEUTRAL_DEFAULTS: dict[tuple[str, ...], Any] = {
    ("grounding", "object_view_prob"): 0.0,
    ("backbone", "vlm", "init_std"): 0.02,
    ("backbone", "vlm", "context_order"): "instruction_first",
    ("data", "instruction"): "original",
    ("train", "keep_steps"): [],
    ("train", "lr_projector"): 0.0,
    # the whole section at its defaults (kept equal to to_dict(NavilaConfig()) by a test: a new field
    # of NavilaConfig goes in here too, with its default)
    ("backbone", "navila"): {"model_dir": "", "expect_hidden_size": 0, "attn_implementation": "sdpa", "dtype": "float32",
                             "gradient_checkpointing": False, "tuned_vision_layers": 0, "lora_rank": 0,
                             "lora_alpha": 16.0, "lora_dropout": 0.0,
                             "lora_targets": ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"],
                             "max_answer_tokens": 16, "unparsable": "forward"},
    # the whole section at its defaults (no DAgger; kept equal to to_dict(DaggerConfig()) by a test)
    ("dagger",): {"rounds": 0, "beta": 0.75, "updates_per_round": 0, "learner": "sample", "max_steps_factor": 2.0},
}


def run_key(cfg: Any, keep: int = 0) -> str:
    """The hash a run directory is named by: ``config_hash`` of the resolved config without the
    ``KEY_NEUTRAL_DEFAULTS`` fields that hold their neutral value. ``keep`` = k keeps the first k
    of them in the hash: the key a run got while only those k existed and were part of every key,
    which ``finevln reproduce`` also looks for."""
    return config_hash(without_neutral_defaults(to_dict(cfg), keep=keep))


def without_neutral_defaults(data: dict[str, Any], prefix: tuple[str, ...] = (), keep: int = 0) -> dict[str, Any]:
    """``data`` (a ``to_dict`` of the experiment config, or of its section at ``prefix``, e.g.
    ``("backbone", "vlm")``) without the ``KEY_NEUTRAL_DEFAULTS`` fields after the first ``keep``
    that hold their neutral value; a cache key or identity built from it stays what it was before
    those fields existed."""
    import copy

    data = copy.deepcopy(data)
    for path, neutral in list(KEY_NEUTRAL_DEFAULTS.items())[keep:]:
        if path[:len(prefix)] != prefix or len(path) == len(prefix):
            continue
        node: Any = data
        for part in path[len(prefix):-1]:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and path[-1] in node and node[path[-1]] == neutral:
            del node[path[-1]]
    return data
