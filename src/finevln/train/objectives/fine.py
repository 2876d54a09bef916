"""FINE's objective, Eq. (total): L_total = w_a L_action + w_e L_exp + w_i L_imp, with the
two-phase weights of ``fine/schedule.py``, the gradient balance and per-group clipping.

Every navigation run trains it: the baseline (``fine.method=baseline``) is "the same run with
w_e = w_i = 0" and the same step budget (the action weight keeps its schedule), and so is the
capacity-matched control (``fine.method=control``). L_action, L_exp and L_imp are the policy's
(``PolicyOutput``: L_exp and L_imp are zeros without FINE); this module only weights them.

Gradient balance (``train.grad_norm_every`` > 0, where FINE's terms have weight): every N steps,
each weighted term's gradient norm into the shared backbone (gn_action, gn_exp, gn_imp) is
measured and, with ``fine.aux_grad_ratio`` > 0, FINE's ``aux_grad_scale`` is set so that the
auxiliary gradient into the backbone is at most ratio x the action's. The scale is a buffer of
the policy's FINE module, so it is saved with the model weights; the objective keeps no state.
In one process each term's measuring backward also gives its share of the step's gradient
(accumulated into ``.grad``; the trainer's backward skips the three terms), so a measuring step
costs three backward passes, not four; under DDP the step's own backward still runs (it reduces
the gradients across ranks).

Per-group clipping (``train.grad_clip_mode=per_group``, where the policy has FINE's
training-only heads): the heads (SGAD, P_imp, the target projection) are clipped as their own
group, so their large early gradients do not shrink the backbone's step; the trainer clips the
rest.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable

import torch
from torch import nn

from finevln.fine.module import training_only_parameters
from finevln.fine.schedule import LossWeights, loss_weights
from finevln.train.distributed import DistInfo, mean_across_ranks
from finevln.train.fsdp import plain, term_gradient_norms_by_forward
from finevln.train.objectives.base import ObjectiveBase, ObjectiveSetup, StepContext, clip_limit

if TYPE_CHECKING:
    from finevln.backbones.policy import FinePolicy, PolicyOutput

TERMS = ("action", "exp", "imp")  # the terms of Eq. (total), as this objective names them


def weighted_terms(out: "PolicyOutput", weights: LossWeights) -> dict[str, torch.Tensor]:
    """The three terms of Eq. (total), each times its weight."""
    return {"action": weights.w_a * out.action_loss, "exp": weights.w_e * out.aux["exp"],
            "imp": weights.w_i * out.aux["imp"]}


def term_gradient_norms(terms: dict[str, torch.Tensor], params: list[nn.Parameter],
                        norm_over: list[nn.Parameter] | None = None, accumulate: bool = False) -> dict[str, float]:
    """The gradient norm of each loss term with respect to ``norm_over`` (default: ``params``),
    each term's gradient taken with respect to ``params``. ``accumulate=False``: ``.grad`` is not
    touched (the step's own backward follows on the same graph); ``True``: each term's gradient is
    accumulated into ``.grad``, as the trainer's backward of their sum would, so that backward can
    be skipped (one backward per term instead of one per term plus the step's own)."""
    counted = {id(p) for p in (params if norm_over is None else norm_over)}
    out = {}
    for name, term in terms.items():
        if not term.requires_grad:
            out[name] = 0.0
            continue
        grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
        sq = 0.0
        for p, g in zip(params, grads):
            if g is None:
                continue
            if id(p) in counted:
                sq += float((g.float() ** 2).sum())
            if accumulate:
                if p.grad is None:
                    p.grad = g
                else:
                    p.grad += g
        out[name] = math.sqrt(sq)
    return out


def accumulate_term_gradients(terms: dict[str, torch.Tensor], params: list[nn.Parameter],
                              shared: list[nn.Parameter]) -> dict[str, float]:
    """Each term's own backward into ``.grad`` (``params``), returning its gradient norm over ``shared``."""
    return term_gradient_norms(terms, params, norm_over=shared, accumulate=True)


def balance_aux_gradient(policy: "FinePolicy", weighted: dict[str, torch.Tensor], ratio: float,
                         info: DistInfo, measure: Callable[[list[nn.Parameter]], dict[str, float]] | None = None
                         ) -> dict[str, float]:
    """Measure each weighted term's gradient norm into the shared backbone (gn_action, gn_exp,
    gn_imp, before any scaling) and, with ``ratio`` > 0, set FINE's aux gradient scale so that
    the auxiliary gradient into the backbone is at most ``ratio`` x the action's:
    s = min(1, ratio * gn_action / (gn_exp + gn_imp)). Averaged over ranks, so every rank
    scales alike; it holds until the next measurement. ``measure(shared)`` replaces the
    measurement (FSDP: ``fsdp.term_gradient_norms_by_forward``)."""
    shared = [p for p in policy.backbone.parameters() if p.requires_grad]
    scale = float(policy.fine.aux_grad_scale)
    norms = term_gradient_norms(weighted, shared) if measure is None else measure(shared)
    raw = {"gn_action": norms["action"], "gn_exp": norms["exp"] / max(scale, 1e-12),
           "gn_imp": norms["imp"] / max(scale, 1e-12)}
    raw = mean_across_ranks(raw, info)
    aux = raw["gn_exp"] + raw["gn_imp"]
    if ratio > 0 and aux > 0:
        policy.fine.aux_grad_scale.fill_(min(1.0, ratio * raw["gn_action"] / aux))
    return {**raw, "aux_grad_scale": float(policy.fine.aux_grad_scale)}


class FineObjective(ObjectiveBase):
    name = "fine"

    def __init__(self, policy: "FinePolicy", setup: ObjectiveSetup) -> None:
        super().__init__(policy, setup)
        cfg = setup.cfg
        self.fine_cfg, self.total_steps, self.info = cfg.fine, setup.total_steps, setup.info
        self.has_fine = policy.fine is not None
        self.every = cfg.train.grad_norm_every
        self.ratio = cfg.fine.aux_grad_ratio
        self.sharded = cfg.train.strategy == "fsdp"  # measured by extra forwards after the step's backward
        self.per_group = cfg.train.grad_clip_mode == "per_group"
        self.limit = clip_limit(cfg)

    def weights(self, step: int) -> LossWeights:
        return loss_weights(step, self.total_steps, self.fine_cfg)

    def forward_kwargs(self, step: int) -> dict[str, Any]:
        return {"phase": self.weights(step).phase}  # kappa: counterfactual negatives only in phase 2

    def measures(self, step: int) -> bool:
        """A gradient-balance step: every ``train.grad_norm_every`` steps, where FINE's terms have weight."""
        w = self.weights(step)
        return bool(self.every and self.has_fine and step % self.every == 0 and (w.w_e or w.w_i))

    def logs_step(self, step: int) -> bool:
        return self.measures(step)  # every measurement is logged

    def loss(self, ctx: StepContext, out: "PolicyOutput") -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        w = self.weights(ctx.step)
        # Eq. (total): L_total = w_a L_action + w_e L_exp + w_i L_imp
        return weighted_terms(out, w), {"w_a": w.w_a, "w_e": w.w_e, "w_i": w.w_i, "phase": w.phase}

    def before_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        if self.sharded or not self.measures(ctx.step):
            return {}
        weighted = {k: terms[k] for k in TERMS}
        if ctx.info.enabled:  # DDP reduces the gradients in the trainer's backward: measure, then that backward
            return balance_aux_gradient(ctx.policy, weighted, self.ratio, ctx.info)
        # one process: each term's own backward is the measurement and its part of the step's gradient
        trainable = [p for g in ctx.optimizer.param_groups for p in g["params"] if p.requires_grad]
        logs = balance_aux_gradient(ctx.policy, weighted, self.ratio, ctx.info,
                                    measure=lambda shared: accumulate_term_gradients(weighted, trainable, shared))
        ctx.backpropagated.update(TERMS)
        return logs

    def after_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        """FSDP: one more forward and backward per term (``fsdp.term_gradient_norms_by_forward``)."""
        if not (self.sharded and self.measures(ctx.step)):
            return {}
        w = self.weights(ctx.step)
        trainable = [p for g in ctx.optimizer.param_groups for p in g["params"]]
        return balance_aux_gradient(ctx.policy, {k: terms[k] for k in TERMS}, self.ratio, ctx.info, measure=lambda shared: (
            term_gradient_norms_by_forward(lambda: weighted_terms(ctx.forward(), w), list(TERMS), shared, trainable,
                                           ctx.rng, ctx.info.device)))

    def before_optimizer_step(self, ctx: StepContext, params: list[nn.Parameter]
                              ) -> tuple[list[nn.Parameter], dict[str, float]]:
        # with FSDP the gradients are DTensor shards: clip_grad_norm_ reduces over them (the global
        # norm) and returns a replicated DTensor, made a plain tensor here
        heads = {id(p) for p in training_only_parameters(ctx.policy.fine)} if ctx.policy.fine is not None else set()
        if not (self.per_group and heads):
            return params, {}
        head_norm = plain(torch.nn.utils.clip_grad_norm_([p for p in params if id(p) in heads], self.limit))
        return [p for p in params if id(p) not in heads], {"grad_norm_heads": float(head_norm)}

    def before_training(self, policy: "FinePolicy", dataset: Any) -> None:
        """The teacher statistics of Eq. (lexp)'s targets (buffers, refitted before every run, not saved)."""
        if policy.fine is None:
            return
        policy.fine.fit_to_data(dataset)
        if not self.sharded:  # FSDP placed every buffer on the device already
            policy.fine.to(self.info.device)
