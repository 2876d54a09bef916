"""Errors a user can fix (bad input, data, checkpoint, a held lock, an incomplete
evaluation): the CLI prints their one-line message and exits 2, without a traceback."""

from __future__ import annotations


class FinevlnError(Exception):
    """An expected failure whose message names the file, field, episode or URL at fault."""
