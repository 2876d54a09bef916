"""FINE's configuration: one frozen dataclass holding every switch the paper ablates.

``method`` names the comparison a run belongs to; the paper's ablations (Table "Design choices")
are the other fields:

| run                                    | setting                                       |
| -------------------------------------- | --------------------------------------------- |
| baseline                               | ``method=baseline`` (no tokens, no aux losses) |
| FINE                                   | ``method=fine`` (the default)                  |
| capacity-matched control               | ``method=control`` (tokens and l_t, w_e = w_i = 0) |
| shuffled-future placebo                | ``method=placebo`` (the loader draws targets from another episode) |
| S = 2 / 10 / 18 slots                  | ``num_slots``                                 |
| semantic only / geometric only         | ``geometric_target=False`` / ``semantic_target=False`` |
| cross-episode negatives only           | ``world_model_negatives=False``               |
| + world-model rollouts                 | ``world_model_negatives=True`` (default)      |
| w/o token-isolation mask               | ``isolation_mask=False``                      |
| random explicit initialisation         | ``slot_init="random"``                        |
| explicit only / implicit only          | ``implicit=False`` / ``explicit=False``       |
| no detector (not in the paper)         | ``location_cue=none``                         |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

from finevln.core.config import Fraction, NonNegFloat, PosFloat, PosInt, Range, Rule

# Whose auxiliary heads (SGAD, P_imp) exist and whose L_exp / L_imp count.
TRAINS_AUX = ("fine", "placebo")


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

    # baseline: no tokens, no auxiliary losses; fine: Eq. (total); control: the capacity-matched
    # control, FINE's tokens and l_t attached with w_e = w_i = 0 (no SGAD, no P_imp); placebo: FINE
    # trained on the targets of another episode (the loader swaps them, a fixed derangement)
    method: Literal["baseline", "fine", "control", "placebo"] = "fine"
    num_slots: Annotated[int, Range(ge=1, hint="the paper uses 2, 10 or 18")] = 10  # S, ordered landmark slots, Eq. (slots)
    explicit: bool = True  # the S explicit landmark tokens E^exp_t and L_exp
    implicit: bool = True  # the implicit future token e^imp_t and L_imp
    semantic_target: bool = True  # ||s_hat - s||^2 term of Eq. (lexp)
    geometric_target: bool = True  # beta ||g_hat - g||^2 term of Eq. (lexp)
    beta: NonNegFloat = 1.0  # Eq. (lexp) weight of the geometric term
    # Teacher features live on arbitrary scales (f_enc activations, metric geometry): each
    # channel of s and g is standardised with training-set statistics (buffers fitted before
    # training) so that beta = 1 balances the two terms. False = raw teacher features. Each
    # squared norm of Eq. (lexp) is divided by its width (the "masked MSE" of the text,
    # ||.||^2 / D), so L_exp starts near 1 + beta like L_action.
    standardize_targets: bool = True
    temperature: Annotated[float, Range(gt=0, hint="paper: 0.07")] = 0.07  # lambda, Eq. (infonce)
    contrastive_dim: PosInt = 128  # d_e, width of z_t = P_imp(e~imp_t)
    # How z and the pooled teacher feature y meet in the cosine of Eq. (infonce):
    # "identity" (the paper: s(z, y) with y itself) = P_imp maps the implicit token into y's
    # space (width Ds; contrastive_dim is then unused); "linear" = both go to a d_e =
    # contrastive_dim space, y through a learned training-only projection of the detached target.
    target_projection: Literal["linear", "identity"] = "identity"
    isolation_mask: bool = True  # Sec. Training and Inference: block exp <-> imp attention
    slot_init: Literal["text_rank", "random"] = "text_rank"  # "text_rank" = Eq. (slots); "random" = learned free queries
    world_model_negatives: bool = True  # H_cf of Eq. (negative_sets) in phase 2
    oae_heads: PosInt = 4  # heads of the OAE cross-attention (must divide H)
    qpool_heads: PosInt = 4  # heads of the QPool cross-attention (must divide H)
    mlp_ratio: PosFloat = 4.0  # hidden width / H (or / the bottleneck width) of the OAE and QPool feed-forward blocks
    # Bottleneck widths of the OAE and QPool attention + feed-forward blocks (0 = H, as above):
    # the block runs at this width between an input projection from H and an output projection
    # back to H, the residual stream staying at H (fine/blocks.py). The paper gives neither
    # module's width; at H = 3584 a width of 512 cuts FINE's inference parameters from 4.0% to
    # well under 1% of the 8.29B model (benchmarks/inference_overhead.py).
    oae_width: Annotated[int, Range(ge=0, hint="0 = the backbone hidden size H")] = 0
    qpool_width: Annotated[int, Range(ge=0, hint="0 = the backbone hidden size H")] = 0
    sgad_depth: PosInt = 2  # SGAD pre-norm decoder layers
    sgad_width: PosInt = 128  # SGAD model width
    sgad_heads: PosInt = 4  # SGAD attention heads (must divide sgad_width)
    # The location cue l_t of the explicit slots. "detector" (the compiled paper: "at each
    # observation, Grounding DINO localizes the corresponding objects and provides a location cue
    # l_t"; inference removes only the future observations and the supervision modules): the
    # detector's boxes at every observation, in training and at test time. "none": the
    # no-detector variant, the learned "no box" token in place of l_t in training and at test
    # time alike, so that training equals testing.
    location_cue: Literal["detector", "none"] = "detector"
    # Gradient balance (the paper gives no value; docs/fine.md): the auxiliary gradient that
    # reaches the shared backbone (through the processed FINE tokens) is scaled so that its norm
    # is at most aux_grad_ratio x the action term's, measured every train.grad_norm_every steps;
    # the training-only heads (SGAD, P_imp) still get their full gradient. 0 = off (unscaled).
    aux_grad_ratio: Annotated[float, Range(ge=0, hint="0 = off")] = 1.0
    phase_split: Fraction = 0.5  # fraction of training in phase 1 (paper: the first half)

    RENAMED: ClassVar[dict[str, str]] = {
        "enabled": "fine.method (false = baseline)", "aux_weights_zero": "fine.method=control",
        "shuffled_future": "fine.method=placebo", "location_token_at_inference": "fine.location_cue (false = none)",
        "box_dropout": "fine.location_cue=none (which replaced box_dropout=1.0)"}
    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("explicit", lambda c: c.method == "baseline" or c.explicit or c.implicit,
             "explicit and implicit are both off; set method=baseline for a baseline"),
        Rule("semantic_target", lambda c: not c.explicit or c.semantic_target or c.geometric_target,
             "semantic_target and geometric_target are both off; turn one on or set explicit=false"),
        Rule("oae_width", lambda c: c.oae_width % c.oae_heads == 0, "{oae_width} is not divisible by oae_heads={oae_heads}"),
        Rule("qpool_width", lambda c: c.qpool_width % c.qpool_heads == 0,
             "{qpool_width} is not divisible by qpool_heads={qpool_heads}"),
        Rule("sgad_heads", lambda c: c.sgad_width % c.sgad_heads == 0,
             "sgad_width={sgad_width} is not divisible by sgad_heads={sgad_heads}"),
    )

    @property
    def attached(self) -> bool:
        """Whether FINE's tokens are in the context (every method but the baseline)."""
        return self.method != "baseline"

    @property
    def num_explicit(self) -> int:
        return self.num_slots if (self.attached and self.explicit) else 0

    @property
    def num_implicit(self) -> int:
        return 1 if (self.attached and self.implicit) else 0

    @property
    def num_tokens(self) -> int:
        """Extra tokens appended to the backbone context: S + 1, S, 1 or 0."""
        return self.num_explicit + self.num_implicit

    @property
    def trains_aux(self) -> bool:
        """Whether the auxiliary heads (SGAD, P_imp) exist and their losses count."""
        return self.method in TRAINS_AUX
