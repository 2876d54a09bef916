"""Concurrent sessions' steps in one forward: a short batching window.

The first step to arrive while no batch is being gathered leads: it waits until no other step
has arrived for ``window_s`` (each arrival restarts the window, for at most ``max_wait_s`` in all:
the replies of one batch go out one by one, so the same robots' next steps arrive spread over a
few ms) or until every live session has a step waiting (nobody else can join), then for the
model lock, gathers once more the same way (the batch before it has just answered its robots,
whose next steps arrive now: without this, two groups of robots would take turns at the model
for good, each waiting out the other's forward), takes every step waiting by then and runs them
as one batch; the others wait for their row. While one batch computes, the next gathers (so under load batches fill without any
window), a step waits at most one window beyond the lock, and a single session never waits
(it is every live session at once).

Per-session state stays apart: each step's frame goes through its own session's agent
(``PolicyAgent.observe_batch``: its frame history, instruction, landmark slots, boxes), the
rows are stacked with the instruction padded on the right under ``instruction_mask`` (the
embedded backbones read positions from the mask, ``real_positions``, so a padded row computes
what it computes alone), and each row's decision goes back to its own session.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, fields, replace
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import torch

from finevln.core.batch import NavBatch


def stack_inference_batches(batches: list[NavBatch]) -> NavBatch:
    """B = 1 inference batches of different sessions -> one (B, ...) batch. Instructions of
    different lengths are padded on the right (id 0, ``instruction_mask`` False); every other
    field has the same shape in every row (the policy's dims)."""
    li = max(b.instruction_ids.shape[1] for b in batches)

    def pad(t: torch.Tensor, value: Any) -> torch.Tensor:
        return torch.nn.functional.pad(t, (0, li - t.shape[1]), value=value)

    out = {}
    for f in fields(NavBatch):
        parts = [getattr(b, f.name) for b in batches]
        if f.name == "instruction_ids":
            parts = [pad(p, 0) for p in parts]
        elif f.name == "instruction_mask":
            parts = [pad(p, False) for p in parts]
        out[f.name] = None if parts[0] is None else torch.cat(parts, 0)
    return replace(batches[0], **out)


def split_decision(decision: Any, rows: int) -> list[Any]:
    """A batched decision -> one B = 1 decision per row, in the shape ``to_command`` reads
    (a tensor, a tuple of tensors, or a list with one entry per sample)."""
    if isinstance(decision, torch.Tensor):
        return [decision[i: i + 1] for i in range(rows)]
    if isinstance(decision, tuple):
        per_part = [split_decision(part, rows) for part in decision]
        return [tuple(p[i] for p in per_part) for i in range(rows)]
    if isinstance(decision, list):
        return [decision[i: i + 1] for i in range(rows)]
    raise TypeError(f"cannot split a decision of type {type(decision).__name__} into rows")


@dataclass
class PendingStep:
    agent: Any  # the session's PolicyAgent fork
    rgb: np.ndarray  # (H, W, 3) uint8
    boxes: Any  # (boxes (1, S, 4), valid (1, S)) or None
    done: threading.Event = field(default_factory=threading.Event)
    command: Any = None
    error: BaseException | None = None
    timing: dict[str, float] = field(default_factory=dict)


def run_batch(steps: list[PendingStep]) -> None:
    """One forward for ``steps`` (all on agents forked from one agent): f_enc once over the
    frames of each size, each session's own batch, the policy over the stacked rows."""
    t0 = time.perf_counter()
    agent = steps[0].agent
    by_size: dict[tuple[int, ...], list[int]] = {}
    for i, s in enumerate(steps):
        by_size.setdefault(s.rgb.shape, []).append(i)
    features: list[Any] = [None] * len(steps)
    for rows in by_size.values():
        frames = np.stack([steps[i].rgb for i in rows])
        feats = agent.processor.frame_features(frames).to(agent.device)  # X_t (b, Np, Df)
        for k, i in enumerate(rows):
            features[i] = feats[k: k + 1]
    ready, batches = [], []
    for s, feats in zip(steps, features):
        try:
            batches.append(s.agent.observe_batch(SimpleNamespace(rgb=s.rgb), boxes=s.boxes, features=feats))
            ready.append(s)
        except Exception as e:  # this session's state refused the frame: only its request fails
            s.error = e
    t1 = time.perf_counter()
    if ready:
        with torch.no_grad():
            decision = agent.policy.act(stack_inference_batches(batches))
        for s, row in zip(ready, split_decision(decision, len(ready))):
            s.command = agent.policy.backbone.to_command(row)
    t2 = time.perf_counter()
    for s in steps:
        s.timing = {"vision": t1 - t0, "policy": t2 - t1, "batch_size": len(steps)}


MAX_WAIT_WINDOWS = 5  # a leader waits at most this many windows in all


class StepBatcher:
    """Gathers concurrent steps (until none arrived for ``window_s``, at most ``max_wait_s``,
    default ``MAX_WAIT_WINDOWS`` windows) and runs them together under ``model_lock``.
    ``live_sessions()``: how many sessions could send a step (the window closes early once
    they all have)."""

    def __init__(self, window_s: float, model_lock: threading.Lock, live_sessions: Callable[[], int],
                 run: Callable[[list[PendingStep]], None] = run_batch, max_wait_s: float | None = None) -> None:
        if window_s < 0:
            raise ValueError(f"batch window {window_s} s must be >= 0")
        self.window_s, self.model_lock, self.live_sessions, self.run = window_s, model_lock, live_sessions, run
        self.max_wait_s = MAX_WAIT_WINDOWS * window_s if max_wait_s is None else max(window_s, max_wait_s)
        self._cond = threading.Condition()
        self._pending: list[PendingStep] = []
        self._gathering = False
        self.batches_run = 0
        self.largest_batch = 0

    def submit(self, step: PendingStep) -> PendingStep:
        """Blocks until ``step`` has its command (or its error); returns it."""
        with self._cond:
            self._pending.append(step)
            lead = not self._gathering
            if lead:
                self._gathering = True
            else:
                self._cond.notify_all()  # the leader may close the window early
        if lead:
            self._lead()
        step.done.wait()
        return step

    def _gather(self) -> None:
        """Wait until no step arrived for a window (at most ``max_wait_s``) or every live session
        has one waiting."""
        start = time.perf_counter()
        with self._cond:
            arrived, seen = start, len(self._pending)
            while True:
                now = time.perf_counter()
                if len(self._pending) > seen:  # a step arrived: the window starts again
                    arrived, seen = now, len(self._pending)
                left = min(arrived + self.window_s, start + self.max_wait_s) - now
                if left <= 0 or len(self._pending) >= self.live_sessions():
                    return
                self._cond.wait(left)

    def _lead(self) -> None:
        self._gather()
        steps: list[PendingStep] = []
        try:
            with self.model_lock:  # steps arriving while the previous batch computes join this one
                # the previous batch's robots have just been answered: their next steps arrive
                # now, and waiting a window for them merges two groups that would otherwise take
                # turns at the model for good
                self._gather()
                with self._cond:
                    steps, self._pending = self._pending, []
                    self._gathering = False  # the next step to arrive gathers the next batch
                self.run(steps)
                self.batches_run += 1
                self.largest_batch = max(self.largest_batch, len(steps))
        except BaseException as e:  # a bug in the batched forward: every request in it fails
            for s in steps:
                s.error = s.error or e
        finally:
            for s in steps:
                s.done.set()
