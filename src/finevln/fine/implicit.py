"""The implicit branch: QPool (Eq. (implicit_init)) builds the future-state token e^imp_t from
the frozen feature map X_t = f_enc(o_t); P_imp (Eq. (implicit_proj)) maps the processed token
to the d_e-dim contrastive space (training only)."""

from __future__ import annotations

import torch
from torch import nn

from finevln.fine.blocks import CrossAttentionBlock


class QueryPool(nn.Module):
    """u_t = q + MHA(q, LN(X_t), LN(X_t)); e^imp_t = u_t + MLP(LN(u_t)). (B, Np, Df) -> (B, 1, H).

    A learned query instead of mean pooling, so spatial disparity in X_t survives. ``width``
    (0 = H): the bottleneck width of the attention and feed-forward block (``blocks``).
    """

    def __init__(self, feature_dim: int, hidden: int, heads: int, mlp_ratio: float, width: int = 0):
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, hidden) * 0.02)  # q^imp
        self.block = CrossAttentionBlock(hidden, feature_dim, heads, mlp_ratio, width)

    def forward(self, frozen_features: torch.Tensor) -> torch.Tensor:
        q = self.query.to(frozen_features.dtype).expand(frozen_features.shape[0], -1, -1)
        return self.block(q, frozen_features)


class ImplicitProjector(nn.Module):
    """P_imp: processed implicit token (B, H) -> z_t (B, d_e). Training only."""

    def __init__(self, hidden: int, contrastive_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, contrastive_dim)
        )

    def forward(self, token: torch.Tensor) -> torch.Tensor:
        return self.net(token)


class TargetProjector(nn.Module):
    """Maps a detached pooled teacher feature y (…, Ds) into the d_e space of z for the cosine
    of Eq. (infonce). No gradient reaches the teacher: the input is detached here."""

    def __init__(self, semantic_dim: int, contrastive_dim: int, kind: str = "linear"):
        super().__init__()
        self.kind = kind
        if kind == "linear":
            self.proj = nn.Linear(semantic_dim, contrastive_dim)
        elif kind == "identity":
            if semantic_dim != contrastive_dim:
                raise ValueError(
                    f"target_projection='identity' compares z with y itself: z must have the "
                    f"semantic teacher width {semantic_dim}, got {contrastive_dim}")
        else:
            raise ValueError(f"unknown target projection {kind!r}; known: ['linear', 'identity']")

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        y = y.detach()
        return self.proj(y) if self.kind == "linear" else y
