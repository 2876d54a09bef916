"""Atomic file writes: every artefact is written to a temporary name in the same
directory and renamed into place, so a crash never leaves a half-written file."""

from __future__ import annotations

import contextlib
import gzip
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success. A failed
    write comes out as the ``OSError`` behind it naming ``path`` (``os_error_behind``), also
    when the writer is a library that reports it otherwise (safetensors, torch.save)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the pid in the name lets clean_stale_tmp tell a dead writer's leftover from a live one's
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except Exception as e:
        from finevln.core.errors import FinevlnError

        cause = None if isinstance(e, (ValueError, FinevlnError)) else os_error_behind(e)
        if cause is None or cause.filename not in (None, str(tmp_path), tmp_path):
            raise  # not a failed write (finevln's own errors say what is wrong), or one naming its own file
        raise OSError(cause.errno, cause.strerror, str(path)) from e
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


_OS_ERROR_IN_TEXT = re.compile(r"\(os error (\d+)\)|code: (\d+), kind")


def os_error_behind(e: BaseException) -> OSError | None:
    """The operating system's error behind a failed write, with its errno: ``e`` itself, the
    ``OSError`` a library's own exception was raised during (torch.save into a file object
    reports a short write as ``RuntimeError: [enforce fail at inline_container.cc...]`` while
    handling it), or the one a Rust library prints into its message (safetensors: ``No space
    left on device (os error 28)``). None when there is none."""
    seen: set[int] = set()
    link: BaseException | None = e
    while link is not None and id(link) not in seen:
        if isinstance(link, OSError) and link.errno:
            return link
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    m = _OS_ERROR_IN_TEXT.search(str(e))
    if m:
        code = int(m.group(1) or m.group(2))
        return OSError(code, os.strerror(code))
    return None


_TMP_PID = re.compile(r"^\..+?\.(\d+)(?:\.[^.]+)?\.tmp$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_tmp(root: str | os.PathLike) -> int:
    """Remove the temporary files (``.NAME.PID[.XXXX].tmp``) that a writer killed mid-write
    (or one that hit a full disk before it could clean up) left under ``root``; those of a
    live process are kept. Returns how many were removed."""
    removed = 0
    for path in Path(root).rglob(".*.tmp"):
        m = _TMP_PID.match(path.name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed += 1
    return removed


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> None:
    """JSON, gzip-compressed when the name ends with ``.gz``."""
    data = json.dumps(obj, indent=indent).encode("utf-8")
    if str(path).endswith(".gz"):
        data = gzip.compress(data, mtime=0)
    atomic_write_bytes(path, data)


def read_json(path: str | os.PathLike) -> Any:
    """Read JSON (gzip when the name ends with ``.gz``) with an error that names the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: file does not exist")
    try:
        raw = path.read_bytes()
        if path.suffix == ".gz":
            raw = gzip.decompress(raw)
        return json.loads(raw)
    except (OSError, EOFError, gzip.BadGzipFile, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def append_jsonl(path: str | os.PathLike, row: Any) -> None:
    """Append ``row`` as one JSON line, flushed and fsynced: a progress file that a crash can
    tear only in its last line (``read_progress`` skips it)."""
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_progress(path: str | os.PathLike) -> list[Any]:
    """The rows of a JSON-lines progress file (``append_jsonl``), none when it does not exist;
    a torn line (a crash mid-write) is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


# --------------------------------------------------------------------------- file manifests


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


_HASHED: dict[tuple[str, int, int, int], str] = {}


def sha256_once(path: str | os.PathLike) -> str:
    """``sha256_file``, computed once per process for each (path, inode, size, mtime_ns): an
    artefact verified wherever it is used costs one read per process, and a file replaced or
    rewritten since (another inode, size or modification time) is hashed again."""
    path = Path(path)
    st = path.stat()
    key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)
    if key not in _HASHED:
        _HASHED[key] = sha256_file(path)
    return _HASHED[key]


def file_mismatch(path: str | os.PathLike, want: dict[str, Any], record: str = "the manifest") -> str | None:
    """Why ``path`` differs from the ``{"bytes", "sha256"}`` that ``record`` (a name for the
    message) lists for it: missing, another size, another SHA-256 or none recorded; None when
    it matches. ``bytes`` may be absent (only the hash is recorded)."""
    path = Path(path)
    if not path.is_file():
        return "missing"
    if not want.get("sha256"):
        return f"no SHA-256 recorded in {record}"
    if "bytes" in want and path.stat().st_size != int(want["bytes"]):
        return f"{path.stat().st_size} bytes, {record} says {want['bytes']}"
    if sha256_once(path) != want["sha256"]:
        return f"SHA-256 differs from {record}"
    return None


def file_manifest(directory: str | os.PathLike, exclude: tuple[str, ...] = ()) -> dict[str, dict[str, Any]]:
    """``{relative posix path: {"bytes", "sha256"}}`` of every file under ``directory``."""
    root = Path(directory)
    out: dict[str, dict[str, Any]] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel not in exclude:
            out[rel] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
    return out


def manifest_mismatches(directory: str | os.PathLike, files: dict[str, dict[str, Any]],
                        exclude: tuple[str, ...] = ()) -> list[str]:
    """What differs between ``directory`` and a ``file_manifest`` record: missing, changed
    (size, then SHA-256) and unlisted files, one readable line each; empty when they match."""
    root = Path(directory)
    problems = []
    for rel, want in sorted(files.items()):
        problem = file_mismatch(root / rel, want)
        if problem:
            problems.append(f"{rel}: {problem}")
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel not in files and rel not in exclude:
            problems.append(f"{rel}: not in the manifest")
    return problems
