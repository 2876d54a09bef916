"""FINE's configuration: one frozen dataclass holding every switch the paper ablates.

Paper ablations (Table "Design choices") as config values:

| ablation                               | setting                                       |
| -------------------------------------- | --------------------------------------------- |
| S = 2 / 10 / 18 slots                  | ``num_slots``                                 |
| semantic only / geometric only         | ``geometric_target=False`` / ``semantic_target=False`` |
| cross-episode negatives only           | ``world_model_negatives=False``               |
| + world-model rollouts                 | ``world_model_negatives=True`` (default)      |
| shuffled-future placebo                | ``shuffled_future=True`` (the loader swaps targets) |
| w/o token-isolation mask               | ``isolation_mask=False``                      |
| random explicit initialisation         | ``slot_init="random"``                        |
| explicit only / implicit only          | ``implicit=False`` / ``explicit=False``       |
| baseline                               | ``enabled=False``                             |
| capacity-matched control               | ``aux_weights_zero=True`` (tokens, no aux loss) |
"""

from __future__ import annotations

from dataclasses import dataclass

from finevln.core.config import ConfigError

SLOT_INITS = ("text_rank", "random")
TARGET_PROJECTIONS = ("linear", "identity")


@dataclass(frozen=True)
class FineConfig:
    """FINE (Future-Informed Navigation Encoding) settings.

    Defaults follow the paper where it is exact (S = 10, beta = 1, the two-phase schedule
    switching at half of training, counterfactual negatives in phase 2); the sizes of the
    small modules (heads, MLP ratio, SGAD depth/width) are chosen for the embedded CPU
    backbone and are overridden for a VLM (the paper's SGAD is about 45.6M parameters:
    sgad_width=1024, sgad_depth=2 gives 45.3M at H = 3584). The paper gives no
    value for the InfoNCE temperature lambda: 0.07 (the common value) here; the embedded
    experiments use 0.2, chosen on val_seen (results/protocol_pilot/).
    """

    enabled: bool = True  # False = plain baseline: no tokens, no aux losses
    num_slots: int = 10  # S, ordered landmark slots, Eq. (slots)
    explicit: bool = True  # the S explicit landmark tokens E^exp_t and L_exp
    implicit: bool = True  # the implicit future token e^imp_t and L_imp
    semantic_target: bool = True  # ||s_hat - s||^2 term of Eq. (lexp)
    geometric_target: bool = True  # beta ||g_hat - g||^2 term of Eq. (lexp)
    beta: float = 1.0  # Eq. (lexp) weight of the geometric term
    # Teacher features live on arbitrary scales (f_enc activations, metric geometry): each
    # channel of s and g is standardised with training-set statistics (buffers fitted before
    # training) so that beta = 1 balances the two terms. False = raw teacher features.
    standardize_targets: bool = True
    # "mean": each squared norm of Eq. (lexp) is divided by its width (the "masked MSE" of the
    # text, ||.||^2 / D), so L_exp starts near 1 + beta like L_action; "sum": the literal
    # ||.||^2 (L_exp then scales with D_s + beta D_g).
    explicit_reduction: str = "mean"
    temperature: float = 0.07  # lambda, Eq. (infonce)
    contrastive_dim: int = 128  # d_e, width of z_t = P_imp(e~imp_t)
    # How z and the pooled teacher feature y meet in the cosine of Eq. (infonce):
    # "identity" (the paper: s(z, y) with y itself) = P_imp maps the implicit token into y's
    # space (width Ds; contrastive_dim is then unused); "linear" = both go to a d_e =
    # contrastive_dim space, y through a learned training-only projection of the detached target.
    target_projection: str = "identity"
    isolation_mask: bool = True  # Sec. Training and Inference: block exp <-> imp attention
    slot_init: str = "text_rank"  # "text_rank" = Eq. (slots); "random" = learned free queries
    world_model_negatives: bool = True  # H_cf of Eq. (negative_sets) in phase 2
    shuffled_future: bool = False  # placebo: the loader draws targets from another episode
    aux_weights_zero: bool = False  # capacity-matched control: tokens attached, w_e = w_i = 0
    oae_heads: int = 4  # heads of the OAE cross-attention (must divide H)
    qpool_heads: int = 4  # heads of the QPool cross-attention (must divide H)
    mlp_ratio: float = 4.0  # hidden width / H (or / the bottleneck width) of the OAE and QPool feed-forward blocks
    # Bottleneck widths of the OAE and QPool attention + feed-forward blocks (0 = H, as above):
    # the block runs at this width between an input projection from H and an output projection
    # back to H, the residual stream staying at H (fine/blocks.py). The paper gives neither
    # module's width; at H = 3584 a width of 512 cuts FINE's inference parameters from 4.0% to
    # well under 1% of the 8.29B model (benchmarks/inference_overhead.py).
    oae_width: int = 0
    qpool_width: int = 0
    sgad_depth: int = 2  # SGAD pre-norm decoder layers
    sgad_width: int = 128  # SGAD model width
    sgad_heads: int = 4  # SGAD attention heads (must divide sgad_width)
    box_encoding_freqs: int = 8  # sinusoidal frequencies per box coordinate, PE(B)
    # The compiled paper: "at each observation, Grounding DINO localizes the corresponding objects
    # and provides a location cue l_t", and inference removes only the future observations and
    # the supervision modules: the detector runs at every observation, at training and test time
    # (True). False = the no-detector variant: l_t is the learned "no box" token at test time,
    # which must then be trained with box_dropout = 1.0 so that training equals testing.
    location_token_at_inference: bool = True
    # Train-time probability of replacing l_t by the "no box" token per sample. 0 = the paper;
    # 1.0 = the no-detector variant (with location_token_at_inference = False).
    box_dropout: float = 0.0
    # Gradient balance (the paper gives no value; docs/fine.md): the auxiliary gradient that
    # reaches the shared backbone (through the processed FINE tokens) is scaled so that its norm
    # is at most aux_grad_ratio x the action term's, measured every train.grad_norm_every steps;
    # the training-only heads (SGAD, P_imp) still get their full gradient. 0 = off (unscaled).
    aux_grad_ratio: float = 1.0
    phase_split: float = 0.5  # fraction of training in phase 1 (paper: first half)

    def __post_init__(self) -> None:
        def bad(field: str, msg: str) -> None:
            raise ConfigError(f"fine.{field}: {msg}")

        if self.num_slots < 1:
            bad("num_slots", f"must be >= 1 (the paper uses 2, 10 or 18), got {self.num_slots}")
        if self.enabled and not (self.explicit or self.implicit):
            bad("explicit", "explicit and implicit are both off; set enabled=false for a baseline")
        if self.explicit and not (self.semantic_target or self.geometric_target):
            bad("semantic_target", "semantic_target and geometric_target are both off; "
                "turn one on or set explicit=false")
        if self.beta < 0:
            bad("beta", f"must be >= 0, got {self.beta}")
        if not self.temperature > 0:
            bad("temperature", f"must be > 0 (paper: 0.07), got {self.temperature}")
        if self.contrastive_dim < 1:
            bad("contrastive_dim", f"must be >= 1, got {self.contrastive_dim}")
        if self.explicit_reduction not in ("mean", "sum"):
            bad("explicit_reduction", f"{self.explicit_reduction!r} is not one of ['mean', 'sum']")
        if self.target_projection not in TARGET_PROJECTIONS:
            bad("target_projection", f"{self.target_projection!r} is not one of {list(TARGET_PROJECTIONS)}")
        if self.slot_init not in SLOT_INITS:
            bad("slot_init", f"{self.slot_init!r} is not one of {list(SLOT_INITS)}")
        for name in ("oae_heads", "qpool_heads", "sgad_depth", "sgad_width", "sgad_heads",
                     "box_encoding_freqs"):
            if getattr(self, name) < 1:
                bad(name, f"must be >= 1, got {getattr(self, name)}")
        for name, heads in (("oae_width", "oae_heads"), ("qpool_width", "qpool_heads")):
            width = getattr(self, name)
            if width < 0:
                bad(name, f"must be >= 0 (0 = the backbone hidden size H), got {width}")
            if width and width % getattr(self, heads):
                bad(name, f"{width} is not divisible by {heads}={getattr(self, heads)}")
        if self.sgad_width % self.sgad_heads:
            bad("sgad_heads", f"sgad_width={self.sgad_width} is not divisible by "
                f"sgad_heads={self.sgad_heads}")
        if not self.mlp_ratio > 0:
            bad("mlp_ratio", f"must be > 0, got {self.mlp_ratio}")
        if not 0.0 <= self.box_dropout <= 1.0:
            bad("box_dropout", f"is a probability in [0, 1], got {self.box_dropout}")
        if self.aux_grad_ratio < 0:
            bad("aux_grad_ratio", f"must be >= 0 (0 = off), got {self.aux_grad_ratio}")
        if not 0.0 <= self.phase_split <= 1.0:
            bad("phase_split", f"is a fraction of training in [0, 1], got {self.phase_split}")

    def check_train_equals_test(self) -> None:
        """Refuse to train a location cue that testing will not give: the no-detector variant
        (``location_token_at_inference=false``) tests with the no-box token, so it must train
        with it (``box_dropout=1.0``). Checked when training starts, so that checkpoints of
        older runs still load for evaluation."""
        if self.enabled and self.explicit and not self.location_token_at_inference and self.box_dropout < 1.0:
            raise ConfigError(
                f"fine.box_dropout: location_token_at_inference=false (the no-detector variant) tests with the "
                f"no-box token, so train with it too: set fine.box_dropout=1.0 (got {self.box_dropout}), or keep "
                "the detector at test time (fine.location_token_at_inference=true, the paper)")

    @property
    def num_explicit(self) -> int:
        return self.num_slots if (self.enabled and self.explicit) else 0

    @property
    def num_implicit(self) -> int:
        return 1 if (self.enabled and self.implicit) else 0

    @property
    def num_tokens(self) -> int:
        """Extra tokens appended to the backbone context: S + 1, S, 1 or 0."""
        return self.num_explicit + self.num_implicit

    @property
    def trains_aux(self) -> bool:
        """Whether the auxiliary heads (SGAD, P_imp) exist and their losses count."""
        return self.enabled and not self.aux_weights_zero
