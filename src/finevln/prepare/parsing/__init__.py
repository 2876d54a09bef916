"""Landmark parsing: an instruction -> its ordered landmark phrases (Sec. "Ordered landmark
token construction": "at most M landmark phrases ... in order of mention").

``LandmarkParser.parse(instruction, episode=None) -> list[str]``: concise noun phrases in
mention order, possibly empty. ``episode`` is optional for parsers that read text (``rules``,
``llm``) and required by ``gt``, which returns the embedded benchmark's ground-truth names
(``Episode.landmark_names``) to remove parser noise.

Variants by name through ``PARSERS``; ``CachedParser`` keeps results on disk in an
append-only JSON-lines file keyed by (instruction, parser name, parser version), so every
instruction is parsed once across runs, shards and restarts.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, ClassVar, Literal, Protocol, runtime_checkable

from finevln.core.config import ConfigError, NonNegFloat, NonNegInt, OneOf, PosFloat, Rule
from finevln.core.episodes import Episode
from finevln.prepare.parsing.lexicon import head_noun, normalize_phrase
from finevln.prepare.parsing.llm import LLMParser, LLMParserError
from finevln.prepare.parsing.rules import RuleBasedParser, dedupe_consecutive

__all__ = [
    "CachedParser",
    "GroundTruthParser",
    "LLMParser",
    "LLMParserError",
    "LandmarkParser",
    "PARSERS",
    "ParseCache",
    "ParserConfig",
    "RuleBasedParser",
    "build_parser",
    "dedupe_consecutive",
    "head_noun",
    "normalize_phrase",
]


@runtime_checkable
class LandmarkParser(Protocol):
    name: str
    version: str  # changes whenever the output may change (rules, prompt, model)

    def parse(self, instruction: str, episode: Episode | None = None) -> list[str]: ...


class GroundTruthParser:
    """``gt``: the episode's ground-truth landmark names, in route order (embedded benchmark)."""

    name = "gt"
    version = "gt-v1"

    def parse(self, instruction: str, episode: Episode | None = None) -> list[str]:
        if episode is None:
            raise ValueError("the 'gt' parser reads Episode.landmark_names: pass episode= to parse()")
        names = [str(n) for n in episode.landmark_names]
        for k, n in enumerate(names):
            if not n.strip():
                raise ValueError(f"episode {episode.episode_id}: landmark_names[{k}] is empty")
        return list(names)


def cache_key(instruction: str, parser_name: str, version: str) -> str:
    text = json.dumps([" ".join(instruction.split()), parser_name, version])
    return hashlib.sha256(text.encode()).hexdigest()


class ParseCache:
    """Append-only JSON-lines cache of parses: one ``{"key", "parser", "version",
    "instruction", "landmarks"}`` object a line. Each line is written with one ``write`` on an
    ``O_APPEND`` descriptor and fsynced, so concurrent shards appending to one file and a
    crash mid-write are both safe; a torn last line is ignored on load (``corrupt_lines``)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._entries: dict[str, list[str]] = {}
        self.corrupt_lines = 0
        self._lock = threading.Lock()
        self.reload()

    def reload(self) -> None:
        self._entries.clear()
        self.corrupt_lines = 0
        if not self.path.exists():
            return
        with open(self.path, "rb") as f:
            for raw in f:
                try:
                    row = json.loads(raw)
                    landmarks = row["landmarks"]
                    if not isinstance(landmarks, list) or not all(isinstance(x, str) for x in landmarks):
                        raise ValueError
                    self._entries[str(row["key"])] = landmarks
                except (ValueError, KeyError, TypeError):
                    self.corrupt_lines += 1

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, instruction: str, parser_name: str, version: str) -> list[str] | None:
        hit = self._entries.get(cache_key(instruction, parser_name, version))
        return list(hit) if hit is not None else None

    def put(self, instruction: str, parser_name: str, version: str, landmarks: list[str]) -> None:
        key = cache_key(instruction, parser_name, version)
        row = {"key": key, "parser": parser_name, "version": version, "instruction": instruction,
               "landmarks": list(landmarks)}  # fmt: skip
        line = (json.dumps(row, ensure_ascii=False) + "\n").encode("utf-8")
        with self._lock:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                # A torn line from an earlier crash must not swallow this one.
                if os.fstat(fd).st_size and not self._ends_with_newline():
                    line = b"\n" + line
                os.write(fd, line)
                os.fsync(fd)
            finally:
                os.close(fd)
            self._entries[key] = list(landmarks)

    def _ends_with_newline(self) -> bool:
        with open(self.path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            return f.read(1) == b"\n"


class CachedParser:
    """A parser whose results live in a ``ParseCache``. Parses that the wrapped parser
    counted as skipped (its ``skipped`` Counter grew, e.g. the LLM endpoint failed) are
    returned but not cached, so a rerun tries them again."""

    def __init__(self, parser: LandmarkParser, cache: ParseCache | str | os.PathLike) -> None:
        if isinstance(parser, GroundTruthParser):
            raise ValueError("the 'gt' parser reads the episode, not the text: it needs no cache")
        self.parser = parser
        self.cache = cache if isinstance(cache, ParseCache) else ParseCache(cache)
        self.name = parser.name
        self.version = parser.version
        self.hits = 0
        self.misses = 0

    @property
    def skipped(self):
        return getattr(self.parser, "skipped", None)

    def parse(self, instruction: str, episode: Episode | None = None) -> list[str]:
        hit = self.cache.get(instruction, self.name, self.version)
        if hit is not None:
            self.hits += 1
            return hit
        self.misses += 1
        counter = getattr(self.parser, "skipped", None)
        before = sum(counter.values()) if counter is not None else 0
        result = self.parser.parse(instruction, episode)
        if counter is None or sum(counter.values()) == before:
            self.cache.put(instruction, self.name, self.version, result)
        return result


@dataclass(frozen=True)
class ParserConfig:
    name: Annotated[str, OneOf(PARSERS, "parsers")] = "rules"
    cache: str | None = None  # JSON-lines cache path; None = no cache
    url: str | None = None  # llm: OpenAI-compatible server, e.g. http://127.0.0.1:8000
    model: str | None = None  # llm: model name as the server knows it
    timeout_s: PosFloat = 30.0  # llm
    retries: NonNegInt = 3  # llm
    backoff_s: NonNegFloat = 1.0  # llm
    on_failure: Literal["raise", "skip"] = "raise"  # llm: raise | skip (counted in the parser's `skipped`)
    api_key_env: str | None = None  # llm: name of an environment variable holding a key

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("name", lambda c: c.name != "llm" or bool(c.url and c.model),
             "llm needs parser.url (the chat server) and parser.model"),
        Rule("cache", lambda c: not (c.name == "gt" and c.cache),
             "parser.name=gt reads the episode's landmark names: set parser.cache to null"),
    )


def _build_llm(cfg: ParserConfig) -> LLMParser:
    api_key = os.environ.get(cfg.api_key_env) if cfg.api_key_env else None
    return LLMParser(cfg.url or "", cfg.model or "", timeout_s=cfg.timeout_s, retries=cfg.retries,
                     backoff_s=cfg.backoff_s, on_failure=cfg.on_failure, api_key=api_key)  # fmt: skip


# Name -> constructor from a ParserConfig: the one table of landmark parsers.
PARSERS = {
    "rules": lambda cfg: RuleBasedParser(),
    "llm": _build_llm,
    "gt": lambda cfg: GroundTruthParser(),
}


def build_parser(cfg: ParserConfig | None = None) -> LandmarkParser:
    """The configured parser, wrapped in a ``CachedParser`` when ``cfg.cache`` is set."""
    cfg = cfg or ParserConfig()
    if cfg.name not in PARSERS:
        raise ConfigError(f"unknown parser {cfg.name!r}; known parsers: {', '.join(sorted(PARSERS))}")
    parser = PARSERS[cfg.name](cfg)
    return CachedParser(parser, cfg.cache) if cfg.cache else parser
