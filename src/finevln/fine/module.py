"""Attach FINE to a backbone and export it for inference.

``FineInference`` is what a deployed policy keeps (Sec. Training and Inference): the token
initialisers of Eqs. (slots)-(implicit_init) and the isolation mask, producing the S + 1
extra tokens. ``FineModule`` owns one ``FineInference`` (``.core``) plus the training-only
heads, SGAD and P_imp (and the target projection), and computes L_exp and L_imp from the
tokens after the backbone processed them.

Backbone usage (one training step)::

    tokens = fine.make_tokens(b.landmark_text, b.landmark_valid, visual_tokens,
                              b.current_features, b.current_boxes, b.current_boxes_valid)
    mask = fine.extend_attention_mask(context_padding, causal=True)  # (B, 1, L, L)
    hidden = backbone(inputs_embeds=torch.cat([context, tokens], 1), attention_mask=mask)
    context_h, exp_h, imp_h = fine.split_outputs(hidden)
    losses = fine.aux_losses(hidden[:, -fine.num_tokens:], b.fine, phase, b.landmark_valid)

Location cue: the compiled paper keeps Grounding DINO's location cue l_t at every observation,
so by default (``fine.location_cue=detector``) an exported module reads ``current_boxes`` at test
time as in training; the no-detector variant (``location_cue=none``) feeds the learned "no box"
token in training and at test time.

Gradient balance: ``aux_grad_scale`` (set by the trainer from measured gradient norms,
``fine.aux_grad_ratio``) scales the gradient of L_exp and L_imp where it enters the backbone
(the processed FINE tokens), never the training-only heads' own gradient.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from finevln.core.batch import FineTargets
from finevln.fine.config import FineConfig
from finevln.fine.implicit import ImplicitProjector, QueryPool, TargetProjector
from finevln.fine.losses import explicit_loss_valid_slots, implicit_infonce
from finevln.fine.mask import isolation_mask
from finevln.fine.schedule import uses_counterfactuals
from finevln.fine.sgad import SGAD
from finevln.fine.slots import ObjectAwareEncoder

BOX_ENCODING_FREQS = 8  # sinusoidal frequencies per box coordinate of PE(B) (l_t and SGAD)


def _check(t: torch.Tensor | None, name: str, shape: tuple) -> None:
    """Shape check with a message naming the input; None in ``shape`` = any size."""
    if t is None:
        raise ValueError(f"FINE input {name} is missing (expected shape {shape})")
    if t.ndim != len(shape) or any(e is not None and s != e for s, e in zip(t.shape, shape)):
        want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ValueError(f"FINE input {name} has shape {tuple(t.shape)}, expected {want}")


class _ScaleGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, scale: float) -> torch.Tensor:
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return grad * ctx.scale, None


def scale_gradient(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Identity forward; the gradient flowing back through ``x`` is multiplied by ``scale``."""
    return _ScaleGradient.apply(x, float(scale))


def training_only_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The parameters of FINE's training-only heads (SGAD, P_imp, the target projection): what
    the inference export drops."""
    return [p for name in ("sgad", "p_imp", "target_proj") if getattr(module, name, None) is not None
            for p in getattr(module, name).parameters()]


def _count(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


class FineInference(nn.Module):
    """The inference-time part: ``make_tokens`` and ``extend_attention_mask``, nothing that
    needs future frames, teachers, a detector (by default) or a world model."""

    def __init__(self, cfg: FineConfig, hidden_size: int, text_dim: int, feature_dim: int):
        super().__init__()
        self.cfg = cfg
        self.hidden_size = hidden_size
        self.text_dim = text_dim
        self.feature_dim = feature_dim
        self.oae = None
        self.qpool = None
        for name, heads, width in (("oae", cfg.oae_heads, cfg.oae_width), ("qpool", cfg.qpool_heads, cfg.qpool_width)):
            if width > hidden_size:
                raise ValueError(f"fine.{name}_width={width} is wider than the backbone hidden size {hidden_size}; "
                                 f"it is a bottleneck: 0 (= {hidden_size}) or less")
            if not width and hidden_size % heads:
                raise ValueError(f"fine.{name}_heads={heads} does not divide the backbone hidden size "
                                 f"{hidden_size}; pick a divisor (or a bottleneck fine.{name}_width it divides)")
        if cfg.num_explicit:
            self.oae = ObjectAwareEncoder(cfg.num_slots, text_dim, hidden_size, cfg.oae_heads,
                                          cfg.mlp_ratio, BOX_ENCODING_FREQS, cfg.slot_init, cfg.oae_width)
        if cfg.num_implicit:
            self.qpool = QueryPool(feature_dim, hidden_size, cfg.qpool_heads, cfg.mlp_ratio, cfg.qpool_width)

    @property
    def num_tokens(self) -> int:
        return self.cfg.num_tokens

    @property
    def num_explicit(self) -> int:
        return self.cfg.num_explicit

    def make_tokens(
        self,
        landmark_text: torch.Tensor | None,  # (B, S, Dt) c_j before projection
        landmark_valid: torch.Tensor | None,  # (B, S) bool mu_j
        visual_tokens: torch.Tensor | None,  # (B, Nv, H) V_t
        frozen_features: torch.Tensor | None,  # (B, Np, Df) X_t = f_enc(o_t)
        current_boxes: torch.Tensor | None = None,  # (B, S, 4) normalised xyxy in o_t
        current_boxes_valid: torch.Tensor | None = None,  # (B, S) bool
        visual_mask: torch.Tensor | None = None,  # (B, Nv) bool, True = real visual token
    ) -> torch.Tensor:  # (B, num_tokens, H) packed [E^exp_t; e^imp_t]
        ref = next(t for t in (visual_tokens, frozen_features, landmark_text) if t is not None)
        batch, h = ref.shape[0], self.hidden_size
        parts = []
        if self.oae is not None:
            s = self.cfg.num_slots
            _check(landmark_text, "landmark_text", (batch, s, self.text_dim))
            _check(landmark_valid, "landmark_valid", (batch, s))
            _check(visual_tokens, "visual_tokens", (batch, None, h))
            use_boxes = self.cfg.location_cue == "detector"
            if current_boxes is None or current_boxes_valid is None:
                if use_boxes:
                    raise ValueError("fine.location_cue=detector but no current_boxes were given")
                current_boxes = visual_tokens.new_zeros(batch, s, 4)
                current_boxes_valid = torch.zeros(batch, s, dtype=torch.bool, device=visual_tokens.device)
            _check(current_boxes, "current_boxes", (batch, s, 4))
            _check(current_boxes_valid, "current_boxes_valid", (batch, s))
            parts.append(self.oae(
                landmark_text.to(visual_tokens.dtype), landmark_valid.bool(), visual_tokens,
                current_boxes, current_boxes_valid.bool(), use_boxes=use_boxes, visual_mask=visual_mask,
            ))
        if self.qpool is not None:
            _check(frozen_features, "frozen_features", (batch, None, self.feature_dim))
            parts.append(self.qpool(frozen_features))
        if not parts:  # baseline: nothing attached
            return ref.new_zeros(batch, 0, h)
        dtype = parts[0].dtype
        return torch.cat([p.to(dtype) for p in parts], dim=1)

    forward = make_tokens

    def extend_attention_mask(
        self, context_mask: torch.Tensor, causal: bool = False, dtype: torch.dtype | None = None
    ) -> torch.Tensor:
        """(B, 1, Lc, Lc) additive/bool mask or (B, Lc) padding mask (+ ``causal``) ->
        (B, 1, Lc + n, Lc + n) additive mask with token isolation (see ``fine.mask``)."""
        return isolation_mask(context_mask, self.cfg.num_explicit, self.cfg.num_implicit,
                              isolate=self.cfg.isolation_mask, causal=causal, dtype=dtype)

    def split_outputs(
        self, hidden: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, Lc + n, H) backbone output -> h_t (B, Lc, H), E~exp (B, S or 0, H),
        e~imp (B, 1 or 0, H); the FINE tokens are the last n positions."""
        n, s = self.num_tokens, self.num_explicit
        lc = hidden.shape[1] - n
        if lc < 0:
            raise ValueError(f"hidden states have {hidden.shape[1]} positions, fewer than the {n} FINE tokens")
        return hidden[:, :lc], hidden[:, lc:lc + s], hidden[:, lc + s:]

    def count_parameters(self) -> int:
        return _count(self)


class FineModule(nn.Module):
    """Everything FINE adds at training time. ``grid_hw`` is the f_enc patch grid that
    ``targets.future_*`` are laid out on (Np = grid_h * grid_w)."""

    def __init__(
        self,
        cfg: FineConfig,
        hidden_size: int,
        text_dim: int,
        feature_dim: int,
        semantic_dim: int,
        geometric_dim: int,
        grid_hw: tuple[int, int] = (8, 8),
    ):
        super().__init__()
        self.cfg = cfg
        self.hidden_size = hidden_size
        self.semantic_dim = semantic_dim
        self.geometric_dim = geometric_dim
        self.grid_hw = tuple(grid_hw)
        self.core = FineInference(cfg, hidden_size, text_dim, feature_dim)
        self.sgad = None
        self.p_imp = None
        self.target_proj = None
        if cfg.trains_aux and cfg.explicit:
            self.sgad = SGAD(hidden_size, semantic_dim if cfg.semantic_target else None,
                             geometric_dim if cfg.geometric_target else None, self.grid_hw,
                             cfg.sgad_width, cfg.sgad_depth, cfg.sgad_heads, BOX_ENCODING_FREQS)
        if cfg.trains_aux and cfg.implicit:
            # Eq. (implicit_positive): z = P_imp(e~imp) is compared with y itself (identity) or,
            # as an option, both live in a learned d_e space (linear)
            width = semantic_dim if cfg.target_projection == "identity" else cfg.contrastive_dim
            self.p_imp = ImplicitProjector(hidden_size, width)
            self.target_proj = TargetProjector(semantic_dim, width, cfg.target_projection)
        # gradient balance: set by the trainer from measured gradient norms; saved with the
        # weights so a resumed run continues with the same scale (training-only: not exported)
        self.register_buffer("aux_grad_scale", torch.ones(()))
        # Teacher statistics (fine.standardize_targets): refitted on the training set before
        # every (resumed) run, deterministically, so not saved (inference never uses them);
        # identity until fitted.
        self.register_buffer("semantic_mean", torch.zeros(semantic_dim), persistent=False)
        self.register_buffer("semantic_std", torch.ones(semantic_dim), persistent=False)
        self.register_buffer("geometric_mean", torch.zeros(geometric_dim), persistent=False)
        self.register_buffer("geometric_std", torch.ones(geometric_dim), persistent=False)

    # --- the inference surface, delegated to the core -------------------------------------
    @property
    def num_tokens(self) -> int:
        return self.core.num_tokens

    def make_tokens(self, *args, **kwargs) -> torch.Tensor:
        return self.core.make_tokens(*args, **kwargs)

    forward = make_tokens

    def extend_attention_mask(self, context_mask, causal: bool = False, dtype=None) -> torch.Tensor:
        return self.core.extend_attention_mask(context_mask, causal=causal, dtype=dtype)

    def split_outputs(self, hidden: torch.Tensor):
        return self.core.split_outputs(hidden)

    # --- training-only ----------------------------------------------------------------------
    def set_target_statistics(self, stats: dict[str, torch.Tensor]) -> None:
        """Per-channel mean/std of s and g (keys ``semantic_mean`` ... ``geometric_std``)."""
        for name in ("semantic_mean", "semantic_std", "geometric_mean", "geometric_std"):
            if name in stats:
                value = torch.as_tensor(stats[name], dtype=torch.float32)
                buf = getattr(self, name)
                if value.shape != buf.shape:
                    raise ValueError(f"target statistics {name}: shape {tuple(value.shape)}, expected {tuple(buf.shape)}")
                buf.copy_(value)

    def fit_to_data(self, dataset) -> None:
        """Before training: the teacher statistics of ``dataset`` (when targets are standardised
        and the dataset carries cached targets; see ``finevln.core.statistics.teacher_statistics``)."""
        if not (self.cfg.trains_aux and self.cfg.standardize_targets):
            return
        from finevln.core.statistics import teacher_statistics

        stats = teacher_statistics(dataset)
        if stats is not None:
            self.set_target_statistics(stats)

    def _standardize(self, x: torch.Tensor, kind: str) -> torch.Tensor:
        if not self.cfg.standardize_targets:
            return x.float()
        mean, std = getattr(self, f"{kind}_mean"), getattr(self, f"{kind}_std")
        return (x.float() - mean) / std

    def _zero(self, *tensors: torch.Tensor) -> torch.Tensor:
        """0 with a graph through the given tensors and every trainable parameter, so a
        step with nothing to supervise still backpropagates (and DDP sees every parameter)."""
        zero = tensors[0].new_zeros((), dtype=torch.float32)
        for t in tensors:
            zero = zero + t.sum() * 0.0
        for p in self.parameters():
            if p.requires_grad:
                zero = zero + p.view(-1)[0] * 0.0
        # a baseline has no parameters: a leaf that requires grad still lets backward() run
        return zero if zero.requires_grad else zero.requires_grad_()

    def aux_losses(
        self,
        processed_tokens: torch.Tensor,  # (B, n, H) the FINE positions after the backbone
        targets: FineTargets | None,
        phase: int,
        landmark_valid: torch.Tensor | None = None,  # (B, S) mu_j, to exclude empty slots
    ) -> dict[str, torch.Tensor]:
        """{"exp": L_exp, "imp": L_imp}; a branch that is off, has no head (control) or has
        no valid sample gives 0 with a graph."""
        n, s = self.num_tokens, self.core.num_explicit
        _check(processed_tokens, "processed_tokens", (None, n, self.hidden_size))
        batch = processed_tokens.shape[0]
        scale = float(self.aux_grad_scale)
        if scale != 1.0:  # gradient balance: only what flows back into the backbone
            processed_tokens = scale_gradient(processed_tokens, scale)
        out = {"exp": None, "imp": None}
        if self.sgad is not None and targets is not None:
            out["exp"] = self._explicit(processed_tokens[:, :s], targets, landmark_valid)
        if self.p_imp is not None and targets is not None:
            _check(targets.positive, "targets.positive", (batch, self.semantic_dim))
            z = self.p_imp(processed_tokens[:, -1].float())
            y = self.target_proj(self._standardize(targets.positive, "semantic"))
            cf = (self.target_proj(self._standardize(targets.counterfactual, "semantic"))
                  if targets.counterfactual.shape[1] else None)
            out["imp"] = implicit_infonce(
                z, y, targets.positive_valid, targets.episode_index, cf, targets.counterfactual_valid,
                self.cfg.temperature, use_counterfactual=uses_counterfactuals(phase, self.cfg),
            )
        for key, value in out.items():
            if value is None:
                out[key] = self._zero(processed_tokens)
        return out

    def _explicit(self, tokens: torch.Tensor, targets: FineTargets,
                  landmark_valid: torch.Tensor | None) -> torch.Tensor:
        batch, s = tokens.shape[:2]
        np_ = self.grid_hw[0] * self.grid_hw[1]
        _check(targets.future_patch_mask, "targets.future_patch_mask", (batch, s, np_))
        _check(targets.future_box, "targets.future_box", (batch, s, 4))
        use_sem, use_geo = self.cfg.semantic_target, self.cfg.geometric_target
        pooled = targets.future_frame is not None
        if pooled:
            _check(targets.future_frame, "targets.future_frame", (batch, s))

        def lead(t: torch.Tensor) -> tuple[int, ...]:  # (U,) of a frame pool, else (B, S)
            return (int(t.shape[0]),) if pooled else (batch, s)
        if use_sem:
            _check(targets.future_semantic, "targets.future_semantic", (*lead(targets.future_semantic), np_, self.semantic_dim))
        if use_geo:
            _check(targets.future_geometric, "targets.future_geometric",
                   (*lead(targets.future_geometric), np_, self.geometric_dim))
        slot_valid = targets.future_patch_mask.bool().any(-1)
        if landmark_valid is not None:
            _check(landmark_valid, "landmark_valid", (batch, s))
            slot_valid = slot_valid & landmark_valid.bool()
        b_idx, j_idx = slot_valid.nonzero(as_tuple=True)
        if b_idx.numel() == 0:
            return self._zero(tokens)
        # SGAD and Eq. (lexp) run only on the slots in V_t (with 1-2 landmarks per instruction
        # most of the S slots are empty) and, within a slot, on the patches of B_{t+, j} (K = the
        # largest box here): the targets at those positions alone are gathered and standardised.
        patches = targets.future_patch_mask[b_idx, j_idx]  # (N, Np)
        s_pred, g_pred, index, inside = self.sgad(tokens[b_idx, j_idx].float(),
                                                  targets.future_box[b_idx, j_idx].float(), patches)

        if pooled:
            frame = targets.future_frame[b_idx, j_idx]  # (N,) slot j's future frame in the pool
            if bool((frame < 0).any()):
                raise ValueError("targets.future_frame: a slot with future patches has no frame (-1)")

            def at_box(t: torch.Tensor) -> torch.Tensor:  # (U, Np, D) -> (N, K, D)
                return t[frame[:, None], index]
        else:
            def at_box(t: torch.Tensor) -> torch.Tensor:  # (B, S, Np, D) -> (N, K, D)
                return t[b_idx[:, None], j_idx[:, None], index]
        return explicit_loss_valid_slots(
            s_pred, g_pred,
            self._standardize(at_box(targets.future_semantic), "semantic") if use_sem else None,
            self._standardize(at_box(targets.future_geometric), "geometric") if use_geo else None,
            inside, b_idx, batch, beta=self.cfg.beta,
            use_semantic=use_sem, use_geometric=use_geo, reduction="mean",  # the masked MSE of Eq. (lexp)
        )

    # --- export and accounting --------------------------------------------------------------
    def export_for_inference(self) -> FineInference:
        """A copy of the inference part in eval mode: no SGAD, no P_imp, no target projection."""
        return copy.deepcopy(self.core).eval()

    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """The ``FineInference`` weights of this module (keys without the ``core.`` prefix)."""
        return {k[len("core."):]: v for k, v in self.state_dict().items() if k.startswith("core.")}

    def count_parameters(self) -> dict[str, int]:
        counts = {
            "slots_oae": _count(self.core.oae),
            "qpool": _count(self.core.qpool),
            "sgad": _count(self.sgad),
            "p_imp": _count(self.p_imp) + _count(self.target_proj),
        }
        counts["inference_total"] = self.core.count_parameters()
        counts["training_total"] = _count(self)
        return counts
