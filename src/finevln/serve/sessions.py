"""Served sessions: one robot episode each, with its own agent state (frame history, instruction,
landmarks); idle sessions expire; a cap on how many live at once. Thread-safe: the HTTP server
runs handlers on a thread pool, each session has its own lock so two requests for one session
run in order, and the store's lock only guards the table."""

from __future__ import annotations

import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Callable


class ServeError(Exception):
    """A request the server refuses: HTTP ``status``, a machine-readable ``code``, a message
    that says what is wrong and how to fix it."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(message)
        self.status, self.code, self.message = status, code, message

    def as_json(self) -> dict[str, Any]:
        return {"error": {"code": self.code, "message": self.message, "status": self.status}}


@dataclass
class Session:
    session_id: str
    agent: Any  # a PolicyAgent.fork(): the shared weights, this session's state
    instruction: str
    landmarks: list[str]
    intrinsics: list[list[float]] | None
    created: float
    last_used: float
    steps: int = 0
    stopped: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class SessionStore:
    def __init__(self, max_sessions: int = 16, idle_timeout_s: float = 300.0,
                 clock: Callable[[], float] = time.monotonic, remember_expired: int = 1024) -> None:
        if max_sessions < 1 or idle_timeout_s <= 0:
            raise ValueError("max_sessions must be >= 1 and idle_timeout_s > 0")
        self.max_sessions, self.idle_timeout_s, self.clock = max_sessions, idle_timeout_s, clock
        self._sessions: dict[str, Session] = {}
        self._expired: OrderedDict[str, float] = OrderedDict()  # ids recently expired: a clearer error
        self._remember = remember_expired
        self._lock = threading.Lock()
        self.expired_total = 0

    def __len__(self) -> int:
        with self._lock:
            self._sweep()
            return len(self._sessions)

    def _sweep(self) -> None:
        now = self.clock()
        for sid in [s for s, v in self._sessions.items() if now - v.last_used > self.idle_timeout_s]:
            del self._sessions[sid]
            self._expired[sid] = now
            self.expired_total += 1
        while len(self._expired) > self._remember:
            self._expired.popitem(last=False)

    def add(self, make: Callable[[str], Session]) -> Session:
        with self._lock:
            self._sweep()
            if len(self._sessions) >= self.max_sessions:
                raise ServeError(429, "too_many_sessions",
                                 f"the server holds its cap of {self.max_sessions} sessions; delete one "
                                 f"(DELETE /v1/sessions/ID) or wait for an idle one to expire "
                                 f"({self.idle_timeout_s:g} s)")
            sid = secrets.token_urlsafe(12)
            session = make(sid)
            self._sessions[sid] = session
            return session

    def get(self, sid: str) -> Session:
        with self._lock:
            self._sweep()
            session = self._sessions.get(sid)
            if session is None:
                if sid in self._expired:
                    raise ServeError(404, "session_expired", f"session {sid!r} expired after "
                                     f"{self.idle_timeout_s:g} s idle; create a new one")
                raise ServeError(404, "unknown_session", f"no session {sid!r}; create one with POST /v1/sessions")
            session.last_used = self.clock()
            return session

    def remove(self, sid: str) -> None:
        with self._lock:
            self._sweep()
            if self._sessions.pop(sid, None) is None:
                if sid in self._expired:
                    raise ServeError(404, "session_expired", f"session {sid!r} had already expired")
                raise ServeError(404, "unknown_session", f"no session {sid!r}")
