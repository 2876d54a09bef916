"""Discrete-action policy of the NaVILA class: vision tower features -> projector -> small
causal LM -> a head over STOP / FORWARD / LEFT / RIGHT (optionally a chunk of the next C
actions), trained with class-weighted cross-entropy against the STOP imbalance."""

from __future__ import annotations

import torch
from torch import nn

from finevln.backbones.config import BackboneConfig
from finevln.backbones.small_vlm.vlm import SmallVLM, SmallVLMBackbone, condition_on_fine
from finevln.core.batch import NavBatch
from finevln.core.actions import NUM_ACTIONS, Action

IGNORE = -100


def rebalance_weights(counts: torch.Tensor, mode: str, fixed: tuple[float, ...]) -> torch.Tensor:
    """Class weights against the STOP imbalance, normalised so that their mean under the
    action frequencies is 1 (the loss scale stays that of plain cross-entropy).

    counts: (A,) action counts of the training set."""
    counts = counts.double()
    freq = counts / counts.sum().clamp(min=1)
    if mode == "none":
        w = torch.ones_like(freq)
    elif mode == "fixed":
        w = torch.tensor(fixed, dtype=torch.float64)
    elif mode == "inverse_frequency":
        w = torch.where(counts > 0, 1.0 / freq.clamp(min=1e-12), torch.zeros_like(freq))
    elif mode == "inverse_sqrt_frequency":
        w = torch.where(counts > 0, freq.clamp(min=1e-12).rsqrt(), torch.zeros_like(freq))
    else:
        raise ValueError(f"unknown rebalance mode {mode!r}")
    mean = (w * freq).sum()
    return (w / mean if mean > 0 else torch.ones_like(w)).float()


class DiscreteActionHead(nn.Module):
    def __init__(self, hidden: int, chunk_size: int) -> None:
        super().__init__()
        self.chunk_size = chunk_size
        self.net = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.GELU(),
                                 nn.Linear(hidden, chunk_size * NUM_ACTIONS))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h).view(h.shape[0], self.chunk_size, NUM_ACTIONS)  # (B, C, A)


class DiscretePolicy(SmallVLMBackbone):
    """Satisfies ``Backbone``; h_t is the hidden state of one learned action query (B, 1, H)."""

    kind = "discrete"

    def __init__(self, cfg: BackboneConfig, feature_dim: int, grid_hw: tuple[int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        self.head_cfg = cfg.discrete
        self.vlm = SmallVLM(cfg.vlm, feature_dim, grid_hw, num_queries=1)
        self.head = DiscreteActionHead(cfg.vlm.hidden_size, cfg.discrete.chunk_size)
        self.register_buffer("class_weights", torch.ones(NUM_ACTIONS))
        self.fine_readout = None

    def set_action_frequencies(self, counts: torch.Tensor) -> None:
        """Set the STOP-imbalance class weights from the training set's action counts (A,)."""
        self.class_weights.copy_(rebalance_weights(counts, self.head_cfg.rebalance, self.head_cfg.class_weights))

    def fit_to_data(self, dataset) -> None:
        """What the head takes from the training set before training: the action histogram."""
        self.set_action_frequencies(dataset.action_counts())

    def logits(self, h_t: torch.Tensor, fine_tokens: torch.Tensor | None) -> torch.Tensor:
        return self.head(condition_on_fine(self.fine_readout, h_t, fine_tokens)[:, 0])  # (B, C, A)

    def targets(self, batch: NavBatch) -> torch.Tensor:
        c = self.head_cfg.chunk_size
        if c == 1:
            return batch.action[:, None]
        if batch.action_chunk.shape[1] < c:
            raise ValueError(f"batch.action_chunk has {batch.action_chunk.shape[1]} actions, backbone.discrete.chunk_size={c}")
        chunk = batch.action_chunk[:, :c]
        if not torch.equal(chunk[:, 0], batch.action):
            raise ValueError("batch.action_chunk[:, 0] must equal batch.action (the chunk starts at a_t)")
        return chunk

    def action_loss(self, h_t, fine_tokens, batch):
        """Class-weighted cross-entropy, averaged per sample over its valid chunk positions, then
        over the batch (a plain per-sample mean, so data-parallel averaging is exact)."""
        logits = self.logits(h_t, fine_tokens)
        target = self.targets(batch)
        valid = target != IGNORE
        safe = target.clamp(min=0)
        ce = nn.functional.cross_entropy(logits.flatten(0, 1).float(), safe.flatten(), reduction="none").view_as(target)
        weighted = ce * self.class_weights[safe] * valid
        per_sample = weighted.sum(1) / valid.sum(1).clamp(min=1)
        loss = per_sample.mean()
        accuracy = (logits[:, 0].argmax(-1) == batch.action).float().mean()
        return loss, {"action_ce": loss.detach(), "action_acc": accuracy.detach()}

    @torch.no_grad()
    def act(self, h_t, fine_tokens, stop_threshold: float | None = None):
        """Greedy a_t: (B,) int64 action ids. ``stop_threshold`` (an evaluation-time choice, made on
        val_seen: ``finevln eval --stop-threshold``): STOP exactly where its softmax probability
        exceeds the threshold, else the most likely of the other actions; None = the argmax."""
        logits = self.logits(h_t, fine_tokens)[:, 0]
        if stop_threshold is None:
            return logits.argmax(-1)
        p_stop = torch.softmax(logits.float(), -1)[:, Action.STOP]
        move = logits.clone()
        move[:, Action.STOP] = float("-inf")
        return torch.where(p_stop > stop_threshold, torch.full(p_stop.shape, int(Action.STOP), dtype=torch.long, device=p_stop.device),
                           move.argmax(-1))

    def sample(self, h_t, fine_tokens, generator: torch.Generator):
        """a_t drawn from the head's distribution with ``generator`` (a CPU one): (B,) int64 ids
        (DAgger's learner acts so, as VLN-CE's does)."""
        probs = torch.softmax(self.logits(h_t, fine_tokens)[:, 0].float(), -1).cpu()
        return torch.multinomial(probs, 1, generator=generator)[:, 0]

    @classmethod
    def action_chunk(cls, cfg: BackboneConfig) -> int:
        return cfg.discrete.chunk_size

    def to_command(self, decision: torch.Tensor) -> int:
        """The first sample's action id, for ``NavEnv.step``."""
        action = int(decision[0])
        if not 0 <= action < NUM_ACTIONS:
            raise RuntimeError(f"policy produced action id {action}")
        return action
