"""What an objective is to the trainer: a ``typing.Protocol`` of a few hooks around one step,
and the two records the trainer hands them (``ObjectiveSetup`` once, ``StepContext`` per step).

The trainer builds each objective of the run once (``cls(policy, setup)``), adds its parameter
groups to the optimiser, and then, in every step, in this order (objectives in table order):

1. ``forward_kwargs(step)``: keyword arguments of the policy's forward (FINE: the phase kappa);
2. the policy's forward (the trainer), then ``loss(ctx, out)``: the objective's weighted terms
   (summed by the trainer into the step's loss) and what it logs;
3. ``before_backward(ctx, terms)``, the backward (the trainer), ``after_backward(ctx, terms)``;
   a ``before_backward`` that computes some terms' gradients itself may accumulate them into
   ``.grad`` and name them in ``ctx.backpropagated``: the trainer's backward skips those terms;
4. ``before_optimizer_step(ctx, params)``: may clip a group of its own and hand back the
   parameters the trainer still clips as one group; then the clip and the optimiser step.

``logs_step(step)`` asks for a step to be logged whatever ``train.log_every`` says;
``before_training(policy, dataset)`` runs once before the first step of a process (after any
resume); ``state_dict`` / ``load_state_dict`` travel in the checkpoint's per-rank state (JSON +
safetensors, ``finevln.core.state``), under ``objectives.<name>``, for an exact resume.
``ObjectiveBase`` gives every hook a default that does nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Protocol

import torch
from torch import nn

from finevln.train.distributed import DistInfo

if TYPE_CHECKING:
    from finevln.backbones.policy import FinePolicy, PolicyOutput
    from finevln.core.batch import NavBatch
    from finevln.train.config import ExperimentConfig


@dataclass
class ObjectiveSetup:
    """What building an objective may read."""

    cfg: "ExperimentConfig"
    info: DistInfo
    total_steps: int
    # what the policy started from (run.json's "grounding": the pretrained VLM's path, if any)
    start: dict[str, Any] = field(default_factory=dict)
    log: Callable[[str], None] = print  # where building reports what it reuses or builds

    @property
    def device(self) -> torch.device:
        return self.info.device


@dataclass
class StepContext:
    """One training step as the hooks see it."""

    model: nn.Module  # what the step calls: the policy, its DDP wrapper, or the FSDP-sharded policy
    policy: "FinePolicy"  # the policy itself
    batch: "NavBatch"
    step: int  # 0-based optimisation step
    info: DistInfo
    autocast: Any
    optimizer: torch.optim.Optimizer
    forward_kwargs: dict[str, Any]
    rng: tuple[torch.Tensor, torch.Tensor | None]  # the RNG before the step's forward (fsdp.rng_snapshot)
    # terms whose gradients a before_backward hook already accumulated into .grad (FINE's gradient
    # balance, where it measures each term's gradient anyway); the trainer's backward runs on the rest
    backpropagated: set[str] = field(default_factory=set)

    def forward(self) -> "PolicyOutput":
        """The step's forward once more, under the same autocast and arguments (the caller restores
        the RNG it needs: ``fsdp.term_gradient_norms_by_forward`` does)."""
        with self.autocast:
            return self.model(self.batch, **self.forward_kwargs)


class Objective(Protocol):
    name: str
    record: dict[str, Any]  # what run.json records of it

    def __init__(self, policy: "FinePolicy", setup: ObjectiveSetup) -> None: ...

    def parameter_groups(self) -> dict[str, tuple[float, list[nn.Parameter]]]:
        """Optimiser groups beyond the policy's: name -> (learning rate, parameters)."""

    def forward_kwargs(self, step: int) -> dict[str, Any]: ...

    def loss(self, ctx: StepContext, out: "PolicyOutput") -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """(weighted terms, each a scalar the trainer adds to the step's loss, by term name; logs)."""

    def logs_step(self, step: int) -> bool: ...

    def before_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]: ...

    def after_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]: ...

    def before_optimizer_step(self, ctx: StepContext, params: list[nn.Parameter]
                              ) -> tuple[list[nn.Parameter], dict[str, float]]: ...

    def before_training(self, policy: "FinePolicy", dataset: Any) -> None: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class ObjectiveBase:
    """No-op defaults for every hook of ``Objective``: an objective writes only the ones it needs."""

    name = ""

    def __init__(self, policy: "FinePolicy", setup: ObjectiveSetup) -> None:
        self.record: dict[str, Any] = {}

    def parameter_groups(self) -> dict[str, tuple[float, list[nn.Parameter]]]:
        return {}

    def forward_kwargs(self, step: int) -> dict[str, Any]:
        return {}

    def loss(self, ctx: StepContext, out: "PolicyOutput") -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        return {}, {}

    def logs_step(self, step: int) -> bool:
        return False

    def before_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        return {}

    def after_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        return {}

    def before_optimizer_step(self, ctx: StepContext, params: list[nn.Parameter]
                              ) -> tuple[list[nn.Parameter], dict[str, float]]:
        return params, {}

    def before_training(self, policy: "FinePolicy", dataset: Any) -> None:
        return None

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        return None


def clip_limit(cfg: "ExperimentConfig") -> float:
    """The gradient-norm limit of ``train.grad_clip`` (0 = no clipping: an infinite limit, the
    norm is still measured and checked)."""
    return cfg.train.grad_clip if cfg.train.grad_clip > 0 else float("inf")
