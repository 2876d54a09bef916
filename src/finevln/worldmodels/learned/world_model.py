"""``LearnedWorldModel``: the learned action-conditioned video model as FINE's world model W,
for demonstrations without a simulator (the paper's NanoWM role).

From the context frames up to o_t (``RolloutContext.context_frames``; the last ``context`` of
them, the first repeated when fewer) and the previous action, it generates frames for every
action of the sequence autoregressively and returns those after ``actions[keep_from:]``. It
has no simulator state and no instance boxes: preparation re-detects the landmark on the
generated frames. A rollout whose frames are not finite raises ``NonFiniteRollout`` (a
counted skip in preparation; nothing of it is written)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from finevln.worldmodels.base import NonFiniteRollout, Rollout, RolloutContext
from finevln.worldmodels.learned.checkpoint import action_space, check_compatible, frames_to_tensor, load_model, tensor_to_frames
from finevln.worldmodels.learned.model import NextFrameNet


class LearnedWorldModel:
    """The trained network of ``finevln train-world-model`` (``checkpoint=DIR``), or an
    in-memory ``net`` with its metadata (tests, the benchmark right after training)."""

    needs_env = False

    def __init__(self, env: Any = None, *, env_factory: Callable | None = None, checkpoint: str | Path | None = None,
                 net: NextFrameNet | None = None, meta: dict[str, Any] | None = None) -> None:
        del env, env_factory  # a learned model runs without a simulator
        if net is None:
            if checkpoint is None:
                raise ValueError("the learned world model needs a checkpoint folder written by "
                                 "`finevln train-world-model` (prepare.world_model_path / --world-model-path)")
            net, meta = load_model(checkpoint)
        self.net = net.eval().requires_grad_(False)
        self.meta = dict(meta or {})
        self.source = str(checkpoint) if checkpoint is not None else "in-memory world model"
        sha = str(self.meta.get("weights_sha256", "untracked"))[:12]
        self._identity = f"learned-wm@{self.meta.get('budget', '?')}:{sha}"

    @property
    def identity(self) -> str:
        return self._identity

    @property
    def image_hw(self) -> tuple[int, int]:
        return tuple(self.net.cfg.image_hw)

    def _context(self, context: RolloutContext) -> tuple[torch.Tensor, torch.Tensor]:
        frames = context.context_frames
        if frames is None or not len(frames):
            raise ValueError(f"episode {context.episode.episode_id} step {context.step}: the learned world model "
                             "needs the context frames up to o_t (RolloutContext.context_frames)")
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"context frames must be uint8 (c, H, W, 3), got {frames.dtype}{list(frames.shape)}")
        if tuple(frames.shape[1:3]) != self.image_hw:  # refused, naming the field
            check_compatible({"image_hw": list(self.image_hw), "action_space": action_space()},
                             tuple(frames.shape[1:3]), self.source)
        c = self.net.cfg.context
        frames = frames[-c:]
        if len(frames) < c:
            frames = np.concatenate([np.repeat(frames[:1], c - len(frames), 0), frames])
        past = np.asarray(context.past_actions, np.int64)
        prev = int(past[-1]) if len(past) else self.net.cfg.num_actions
        return frames_to_tensor(frames)[None], torch.tensor([prev])

    def rollout(self, context: RolloutContext, actions: np.ndarray, keep_from: int = 0) -> Rollout:
        actions = np.asarray(actions, dtype=np.int64)
        n = self.net.cfg.num_actions
        if len(actions) and (actions.min() < 0 or actions.max() >= n):
            raise ValueError(f"actions must lie in [0, {n}), got {actions.tolist()}")
        ctx, prev = self._context(context)
        steps = context.step + keep_from + 1 + np.arange(max(0, len(actions) - keep_from), dtype=np.int64)
        if not len(steps):
            h, w = self.image_hw
            return Rollout(rgb=np.zeros((0, h, w, 3), np.uint8), steps=steps)
        with torch.no_grad():
            pred = self.net.rollout(ctx, prev, torch.as_tensor(actions)[None])[0, keep_from:]
        if not torch.isfinite(pred).all():
            raise NonFiniteRollout(f"episode {context.episode.episode_id} step {context.step}: the world model "
                                   "produced non-finite frames")
        return Rollout(rgb=tensor_to_frames(pred), steps=steps)
