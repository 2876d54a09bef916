"""NaVILA's text actions, shared by every backbone that answers in words (``qwen2_5_vl_text``,
``navila``): one parser, one answer table, one head.

The model writes "The next action is move forward 75 cm." / "turn left 30 degrees" / "stop";
distances snap to 25 / 50 / 75 cm and angles to 15 / 30 / 45 degrees, and the answer expands
into a queue of primitive 0.25 m / 15 degree actions (NaVILA's
``evaluation/vlnce_baselines/navila_trainer.py``); an unparsable answer is counted and falls
back to one forward step (NaVILA's fallback) or stop.

``TextActionHead`` is the head as a mixin over a backbone that provides ``embed(ids)``,
``run_lm``, ``lm_head``, ``fine_readout``, ``processor_`` (``text_ids``, ``tokenizer``) and the
``_last_context`` it records in ``encode_context`` under ``torch.no_grad()``: training is
cross-entropy on the teacher-forced answer tokens (FINE's tokens do not read them: the tail is
``fine_blind``), inference is greedy decoding after the prompt, both reading FINE through the
readout on the answer positions' hidden states before ``lm_head``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from finevln.backbones.base import causal_context_mask, extend_positions
from finevln.backbones.small_vlm.vlm import condition_on_fine
from finevln.core.actions import FORWARD_STEP_M, NUM_ACTIONS, TURN_STEP_DEG, Action
from finevln.core.batch import NavBatch

FORWARD_CM = (25, 50, 75)
TURN_DEG = (15, 30, 45)
_ACTION_RE = re.compile(r"\b(stop)\b|forward\s+(\d+(?:\.\d+)?)\s*(cm|centimet\w*|m\b|met\w*)?|"
                        r"turn\s+(left|right)\s+(?:by\s+)?(\d+(?:\.\d+)?)", re.IGNORECASE)


def _snap(value: float, allowed: tuple[int, ...]) -> int:
    return min(allowed, key=lambda a: (abs(a - value), a))


def parse_action_text(text: str) -> list[int] | None:
    """"The next action is move forward 75 cm" -> [FORWARD] * 3; "turn left 30 degrees" ->
    [LEFT] * 2; "stop" -> [STOP]. Distances snap to 25 / 50 / 75 cm, angles to 15 / 30 / 45
    degrees; the first action phrase counts. None when no action phrase is found."""
    m = _ACTION_RE.search(text)
    if m is None:
        return None
    if m.group(1):
        return [int(Action.STOP)]
    if m.group(2) is not None:
        value = float(m.group(2))
        unit = (m.group(3) or "cm").lower()
        if unit == "m" or unit.startswith("met"):
            value *= 100.0
        return [int(Action.MOVE_FORWARD)] * (_snap(value, FORWARD_CM) // round(FORWARD_STEP_M * 100))
    turn = Action.TURN_LEFT if m.group(4).lower() == "left" else Action.TURN_RIGHT
    return [int(turn)] * (_snap(float(m.group(5)), TURN_DEG) // round(TURN_STEP_DEG))


def action_text(actions: list[int]) -> str:
    """The answer for the next primitives (the run of the first action, at most 3): the
    inverse of ``parse_action_text``."""
    first = int(actions[0])
    k = 1
    while k < min(3, len(actions)) and int(actions[k]) == first:
        k += 1
    if first == Action.STOP:
        return "The next action is stop."
    if first == Action.MOVE_FORWARD:
        return f"The next action is move forward {k * round(FORWARD_STEP_M * 100)} cm."
    side = "left" if first == Action.TURN_LEFT else "right"
    return f"The next action is turn {side} {k * round(TURN_STEP_DEG)} degrees."


@dataclass
class TextDecision:
    text: str
    primitives: list[int]  # the expanded primitive actions (Action ids)
    parsed: bool  # False: the answer was unparsable and ``primitives`` is the fallback


class TextActionHead:
    """The text-action head (module docstring). Call ``setup_text_actions`` once the backbone's
    processor exists; list it before the backbone class in the bases, so its ``tail`` and
    ``query_index`` are the ones used."""

    kind = "discrete"
    uses_lm_head = True
    CHUNK = 3  # the answer covers the run of the first action over the next 3 expert actions

    def setup_text_actions(self, max_answer_tokens: int, unparsable: str, end_tokens: list[str],
                           field: str) -> None:
        """``end_tokens``: the tokens that end an answer; the first is appended to every trained
        answer, any of them ends greedy decoding. ``field``: the config section named in messages."""
        self.max_answer = int(max_answer_tokens)
        self.unparsable = unparsable
        tok = self.processor_.tokenizer
        self.stop_ids = [int(tok.convert_tokens_to_ids(t)) for t in end_tokens]
        self.eos_id = self.stop_ids[0]
        # every answer the expert can give, tokenised once: (K, A) ids, -100 padded
        answers: dict[str, list[int]] = {}
        for a in range(NUM_ACTIONS):
            for k in (1, 2, 3):
                t = action_text([a] * k)
                answers[t] = self.processor_.text_ids(t) + [self.eos_id]
        longest = max(len(v) for v in answers.values())
        if longest > self.max_answer:
            raise ValueError(f"answers need {longest} tokens, more than {field}.max_answer_tokens={self.max_answer}")
        self.answer_len = longest
        self._answers = {t: ids + [-100] * (longest - len(ids)) for t, ids in answers.items()}
        self.unparsable_count = 0

    def answer_labels(self, batch: NavBatch) -> torch.Tensor:
        chunk = batch.action_chunk
        rows = []
        for i in range(batch.batch_size):
            acts = [int(batch.action[i])] + [int(a) for a in chunk[i, 1:self.CHUNK].tolist() if a >= 0]
            rows.append(self._answers[action_text(acts)])
        return torch.tensor(rows, dtype=torch.long, device=batch.action.device)

    def tail(self, batch: NavBatch):
        labels = self.answer_labels(batch)
        valid = labels >= 0
        ids = labels.clamp(min=0)
        return self.embed(ids), ids, valid, True

    def query_index(self, prompt_len: int, q: int, device) -> torch.Tensor:
        return torch.arange(prompt_len - 1, prompt_len - 1 + q, device=device)  # the states predicting the answer

    def fit_to_data(self, dataset: Any) -> None:
        return None

    def logits(self, h_t: torch.Tensor, fine_tokens: torch.Tensor | None) -> torch.Tensor:
        h = condition_on_fine(self.fine_readout, h_t, fine_tokens)
        return self.lm_head(h.to(self.lm_head.weight.dtype)).float()

    def action_loss(self, h_t, fine_tokens, batch):
        """Cross-entropy on the answer tokens, per sample over its tokens, then over the batch."""
        labels = self.answer_labels(batch)
        logits = self.logits(h_t, fine_tokens)
        valid = labels >= 0
        ce = nn.functional.cross_entropy(logits.flatten(0, 1), labels.clamp(min=0).flatten(), reduction="none")
        ce = ce.view_as(labels) * valid
        loss = (ce.sum(1) / valid.sum(1).clamp(min=1)).mean()
        correct = ((logits.argmax(-1) == labels) | ~valid).all(1).float().mean()
        return loss, {"answer_ce": loss.detach(), "answer_exact": correct.detach()}

    @torch.no_grad()
    def generate(self, fine_tokens: torch.Tensor | None) -> list[str]:
        """Greedy decoding after the prompt of the last encoded context; FINE's processed tokens
        (computed over the prompt) condition every step through the readout."""
        ctx, p = self._last_context
        seq = ctx.inputs_embeds[:, :p]
        valid = ctx.valid[:, :p]
        pos = ctx.position_ids[..., :p]
        b = seq.shape[0]
        stop = torch.tensor(self.stop_ids, dtype=torch.long, device=seq.device)
        out = torch.zeros(b, 0, dtype=torch.long, device=seq.device)
        done = torch.zeros(b, dtype=torch.bool, device=seq.device)
        for _ in range(self.max_answer):
            hidden = self.run_lm(seq, causal_context_mask(valid), pos)
            token = self.logits(hidden[:, -1:], fine_tokens)[:, 0].argmax(-1)
            token = torch.where(done, torch.full_like(token, self.eos_id), token)
            out = torch.cat([out, token[:, None]], 1)
            done |= torch.isin(token, stop)
            if bool(done.all()):
                break
            seq = torch.cat([seq, self.embed(token[:, None])], 1)
            valid = torch.cat([valid, torch.ones(b, 1, dtype=torch.bool, device=seq.device)], 1)
            pos = extend_positions(pos, 1)
        tok = self.processor_.tokenizer
        return [tok.decode([t for t in row if t not in self.stop_ids], skip_special_tokens=True) for row in out.tolist()]

    @torch.no_grad()
    def act(self, h_t, fine_tokens):
        """One ``TextDecision`` per sample. An unparsable answer is counted
        (``unparsable_count``) and falls back to ``unparsable``: one forward step (NaVILA's
        fallback) or stop."""
        decisions = []
        for text in self.generate(fine_tokens):
            prims = parse_action_text(text)
            if prims is None:
                self.unparsable_count += 1
                fallback = Action.MOVE_FORWARD if self.unparsable == "forward" else Action.STOP
                decisions.append(TextDecision(text, [int(fallback)], False))
            else:
                decisions.append(TextDecision(text, prims, True))
        return decisions

    @classmethod
    def action_chunk(cls, cfg: Any) -> int:
        return cls.CHUNK

    def to_command(self, decision: list[TextDecision]) -> int:
        """The first primitive of the first sample's answer, for ``NavEnv.step``; the agent
        re-plans at every step (receding horizon, like the discrete head's chunks)."""
        action = int(decision[0].primitives[0])
        if not 0 <= action < NUM_ACTIONS:
            raise RuntimeError(f"policy produced action id {action}")
        return action
