"""Argument types for every number on the command line: the parser refuses a value outside
its range with the range in the message (``argument --limit: must be an integer >= 0, got
-1``) and exit 2, before any work starts.

One meaning of 0 across commands: a *limit* of 0 (``eval --limit``, ``demo --eval-limit``,
``reproduce --eval-limit``, ``prepare --max-episodes``) means "no limit", as the experiments'
``eval_limit: 0`` does; every count, size or step number must be positive."""

from __future__ import annotations

import argparse
import math
from typing import Callable


def int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    """An integer >= ``low`` (and <= ``high`` when given)."""
    what = f"an integer >= {low}" if high is None else f"an integer from {low} to {high}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
        return value

    parse.__name__ = what
    return parse


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


positive_int = int_at_least(1)
count = int_at_least(0)
LIMIT = int_at_least(0)  # 0 = no limit (see the module docstring)
PORT = int_at_least(1, 65535)  # a TCP port
