"""Errors a user can fix (bad input, data, checkpoint, a held lock, an incomplete
evaluation): the CLI prints their one-line message and exits 2, without a traceback."""

from __future__ import annotations


class FinevlnError(Exception):
    """An expected failure whose message names the file, field, episode or URL at fault."""


class IntegrityError(FinevlnError, ValueError):
    """A file that differs from the size or SHA-256 its manifest records (or has no record):
    corrupted, modified or not written by finevln; it is refused, never used or re-blessed."""
