"""A synthetic task where the future landmark-box features are a learnable function of the
current view: training FINE's modules (with a one-layer stand-in backbone under the
isolation mask) drives both L_exp and L_imp down on fresh samples."""

import math

import torch
from torch import nn

from finevln.core.batch import FineTargets
from finevln.core.regions import box_patch_mask, pool_region
from finevln.fine import FineConfig, FineModule, for_multihead_attention

B, S, H, DT, DF, DS, DG, GRID = 16, 2, 32, 8, 16, 16, 8, (4, 4)
NP = GRID[0] * GRID[1]
CENTRE = torch.tensor([0.25, 0.25, 0.75, 0.75])


class World:
    """Fixed random maps from the current view to the future teacher features."""

    def __init__(self, g):
        self.w_vis = torch.randn(DF, H, generator=g) / math.sqrt(DF)  # V_t = X_t W (the backbone's view)
        self.w_sem = torch.randn(S, DF, DS, generator=g) / math.sqrt(DF)  # one appearance map per landmark
        self.w_geo = torch.randn(S, DF, DG, generator=g) / math.sqrt(DF)
        self.sem_layout = torch.randn(NP, DS, generator=g) * 0.5  # where in the box what shows
        self.geo_layout = torch.randn(NP, DG, generator=g) * 0.5
        self.text = torch.randn(S, DT, generator=g)

    def batch(self, g):
        x = torch.randn(B, NP, DF, generator=g)  # X_t = f_enc(o_t)
        corners = torch.rand(B, S, 2, generator=g) * 0.5
        boxes = torch.cat([corners, corners + 0.5], -1)
        boxes[:, 0] = CENTRE  # slot 0's landmark: the positive's region (j(i) = 0)
        valid = torch.ones(B, S, dtype=torch.bool)
        mask = box_patch_mask(boxes, valid, GRID)  # B_{t+, j}
        # s_{j,p} = f_j(X_t) + layout_p: the landmark's future appearance is a function of the
        # current view (its global content), laid out over the patches of its future box.
        u = x.mean(1) * math.sqrt(NP)  # (B, Df), unit variance
        sem = torch.einsum("bf,sfd->bsd", u, self.w_sem).unsqueeze(2) + self.sem_layout
        geo = torch.tanh(torch.einsum("bf,sfd->bsd", u, self.w_geo).unsqueeze(2) + self.geo_layout)
        inputs = dict(
            landmark_text=self.text.expand(B, -1, -1), landmark_valid=valid,
            visual_tokens=x @ self.w_vis, frozen_features=x,
            current_boxes=boxes, current_boxes_valid=valid,
        )
        targets = FineTargets(
            future_patch_mask=mask, future_semantic=sem, future_geometric=geo, future_box=boxes,
            positive=pool_region(sem[:, 0], mask[:, 0]), positive_valid=torch.ones(B, dtype=torch.bool),
            episode_index=torch.arange(B), counterfactual=torch.zeros(B, 0, DS),
            counterfactual_valid=torch.zeros(B, 0, dtype=torch.bool),
        )
        return inputs, targets


def test_training_drives_both_losses_down():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    world = World(g)
    cfg = FineConfig(num_slots=S, sgad_width=32, sgad_depth=1, sgad_heads=2, contrastive_dim=16,
                     oae_heads=2, qpool_heads=2, mlp_ratio=2.0, temperature=0.1)
    fine = FineModule(cfg, H, DT, DF, DS, DG, grid_hw=GRID)
    heads = 2
    backbone = nn.TransformerEncoder(
        nn.TransformerEncoderLayer(H, heads, 64, dropout=0.0, batch_first=True, norm_first=True), 1,
        enable_nested_tensor=False)
    opt = torch.optim.Adam(list(fine.parameters()) + list(backbone.parameters()), lr=3e-3)
    history = []
    for step in range(160):
        inputs, targets = world.batch(g)
        tokens = fine.make_tokens(**inputs)
        context = inputs["visual_tokens"]
        mask = fine.extend_attention_mask(torch.ones(B, NP, dtype=torch.bool))
        hidden = backbone(torch.cat([context, tokens], 1), mask=for_multihead_attention(mask, heads))
        losses = fine.aux_losses(hidden[:, -fine.num_tokens:], targets, phase=1)
        opt.zero_grad()
        (losses["exp"] + losses["imp"]).backward()
        opt.step()
        history.append((losses["exp"].item(), losses["imp"].item()))
    first = torch.tensor(history[:10]).mean(0)
    last = torch.tensor(history[-10:]).mean(0)
    assert first[1] > 0.8 * math.log(B)  # chance level at the start
    assert last[0] < 0.6 * first[0], (first, last)
    assert last[1] < 0.5 * first[1], (first, last)
