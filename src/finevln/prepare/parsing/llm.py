"""``llm``: the paper's landmark parse, a fixed prompt sent to an OpenAI-compatible
``/v1/chat/completions`` endpoint (vLLM, Ollama, llama.cpp server, ...), stdlib only.

"The ordered landmark list is extracted offline using a fixed LLM prompt that returns concise
landmark phrases in mention order" (Sec. "Ordered landmark token construction"). The prompt
is fixed and versioned: ``version`` includes a hash of it, so editing the prompt changes every
cache key. Temperature 0. The answer must be a JSON list of non-empty strings (a fenced code
block around it and an object ``{"landmarks": [...]}`` are tolerated).

Failures (endpoint down, timeout, HTTP error, garbage answer) are retried with exponential
backoff; after the last try, ``on_failure="raise"`` raises ``LLMParserError`` naming the URL
and the last problem, ``on_failure="skip"`` returns ``[]`` and counts the reason in
``skipped`` (a ``Counter``) so the caller records it in the manifest and does not cache it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import socket
import time
import urllib.error
import urllib.request
from collections import Counter
from typing import Literal

from finevln.prepare.parsing.rules import dedupe_consecutive
from finevln.core.errors import FinevlnError

SYSTEM_PROMPT = "You extract navigation landmarks from route instructions. You answer with JSON only."

USER_PROMPT = (
    "List the landmarks mentioned in the navigation instruction below: the concrete objects, "
    "furniture, doors, stairs and named rooms the follower will see. Give each as a concise noun "
    "phrase of at most four words, in the order they are first mentioned. Keep colour, material "
    "and shape words (\"the red box\" -> \"red box\"); drop articles, directions, counts and "
    "actions. Answer with only a JSON list of strings, for example "
    "[\"piano\", \"oval door opening\", \"bathtub\"], or [] if there is none.\n\n"
    "Instruction: {instruction}"
)

PROMPT_VERSION = "llm-v1-" + hashlib.sha256((SYSTEM_PROMPT + USER_PROMPT).encode()).hexdigest()[:8]


class LLMParserError(FinevlnError, RuntimeError):
    """The endpoint could not give a valid landmark list after all retries."""


def chat_completions_url(url: str) -> str:
    """Accept a server root ("http://127.0.0.1:8000"), ".../v1" or the full endpoint."""
    url = url.rstrip("/")
    if url.endswith("/chat/completions"):
        return url
    if url.endswith("/v1"):
        return url + "/chat/completions"
    return url + "/v1/chat/completions"


_FENCE = re.compile(r"^```[a-zA-Z]*\s*\n?(.*?)\n?```$", re.S)


def parse_answer(content: str) -> list[str]:
    """The landmark list in a model answer; ``ValueError`` saying what is wrong otherwise."""
    if not isinstance(content, str):
        raise ValueError(f"message content is {type(content).__name__}, not text")
    text = content.strip()
    fenced = _FENCE.match(text)
    if fenced:
        text = fenced.group(1).strip()
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"answer is not JSON ({e.msg}): {content[:120]!r}") from None
    if isinstance(value, dict) and isinstance(value.get("landmarks"), list):
        value = value["landmarks"]
    if not isinstance(value, list):
        raise ValueError(f"answer is JSON {type(value).__name__}, not a list of strings: {content[:120]!r}")
    out = []
    for k, item in enumerate(value):
        if not isinstance(item, str) or not item.strip():
            raise ValueError(f"answer item {k} is {item!r}, not a non-empty string")
        out.append(" ".join(item.strip().split()))
    return dedupe_consecutive(out)


class LLMParser:
    """Landmarks from an OpenAI-compatible chat endpoint given by ``url`` and ``model``."""

    name = "llm"

    def __init__(
        self,
        url: str,
        model: str,
        *,
        timeout_s: float = 30.0,
        retries: int = 3,
        backoff_s: float = 1.0,
        on_failure: Literal["raise", "skip"] = "raise",
        api_key: str | None = None,
        max_tokens: int = 256,
    ) -> None:
        if not url or not model:
            raise ValueError("the llm parser needs parser.url (the server) and parser.model (the model name)")
        if on_failure not in ("raise", "skip"):
            raise ValueError(f"parser.on_failure={on_failure!r}: use 'raise' or 'skip'")
        self.url = chat_completions_url(url)
        self.model = model
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.on_failure = on_failure
        self.api_key = api_key
        self.max_tokens = max_tokens
        self.version = f"{PROMPT_VERSION}@{model}"
        self.skipped: Counter[str] = Counter()

    def _request(self, instruction: str) -> str:
        body = {
            "model": self.model,
            "messages": [
                {"role": "system", "content": SYSTEM_PROMPT},
                {"role": "user", "content": USER_PROMPT.format(instruction=instruction.strip())},
            ],
            "temperature": 0,
            "max_tokens": self.max_tokens,
        }
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(self.url, data=json.dumps(body).encode(), headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
            payload = json.loads(resp.read().decode("utf-8", errors="replace"))
        try:
            return payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise ValueError(f"response has no choices[0].message.content: {str(payload)[:120]!r}") from None

    def parse(self, instruction: str, episode=None) -> list[str]:
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a string, got {type(instruction).__name__}")
        problem, reason = "", ""
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(self.backoff_s * 2 ** (attempt - 1))
            try:
                return parse_answer(self._request(instruction))
            except urllib.error.HTTPError as e:
                problem, reason = f"HTTP {e.code} {e.reason}", "http_error"
                if 400 <= e.code < 500 and e.code not in (408, 429):
                    break  # a bad request or model name will not get better by retrying
            except (socket.timeout, TimeoutError) as e:
                problem, reason = f"no answer within {self.timeout_s:g} s ({e})", "timeout"
            except urllib.error.URLError as e:
                if isinstance(e.reason, (socket.timeout, TimeoutError)):
                    problem, reason = f"no answer within {self.timeout_s:g} s", "timeout"
                else:
                    problem, reason = f"endpoint unreachable ({e.reason})", "unreachable"
            except (ConnectionError, OSError) as e:
                problem, reason = f"endpoint unreachable ({e})", "unreachable"
            except (ValueError, json.JSONDecodeError) as e:
                problem, reason = f"invalid answer: {e}", "invalid_answer"
        message = f"llm parser: {self.url} (model {self.model}) failed after {attempt + 1} tries: {problem}"
        if self.on_failure == "skip":
            self.skipped[reason] += 1
            logging.getLogger(__name__).warning("%s; skipped", message)
            return []
        raise LLMParserError(message)
