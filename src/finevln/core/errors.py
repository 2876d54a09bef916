"""Errors a user can fix (bad input, data, checkpoint, a held lock, an incomplete
evaluation): the CLI prints their one-line message and exits 2, without a traceback."""

from __future__ import annotations

import errno


class FinevlnError(Exception):
    """An expected failure whose message names the file, field, episode or URL at fault."""


class IntegrityError(FinevlnError, ValueError):
    """A file that differs from the size or SHA-256 its manifest records (or has no record):
    corrupted, modified or not written by finevln; it is refused, never used or re-blessed."""


def expected_error(e: BaseException) -> bool:
    """Errors a user can act on: finevln's own (``FinevlnError``, ``ConfigError``), the OS's
    (missing file, no space left, read-only or forbidden output, an endpoint that refuses the
    connection: all ``OSError``) and ``ValueError``, which finevln raises for bad data with the
    file and episode named. Anything else is a bug and keeps its traceback."""
    return isinstance(e, (FinevlnError, OSError, ValueError))


def one_line(e: BaseException) -> str:
    """The message of an expected error on one line, as ``finevln COMMAND: <message>`` prints it."""
    if isinstance(e, OSError) and e.errno and e.strerror:  # raised by the OS: name the file and what to do
        where = f"{e.filename}: " if e.filename else ""
        hint = {errno.ENOSPC: "; free some space and rerun the same command (finished work is kept)",
                errno.EROFS: "; choose a writable output directory",
                errno.EACCES: "; choose an output directory you may write to"}.get(e.errno or 0, "")
        return f"{where}{e.strerror}{hint}"
    text = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)  # KeyError's str() is a repr
    return " ".join(text.split()) or type(e).__name__
