"""``capture_attention``: the OAE's slot attention over [V_t; l_t] and QPool's over X_t are
exposed without changing the computation (bit-identical tokens with and without capturing)."""

import pytest
import torch

from finevln.fine.blocks import CrossAttentionBlock, attention_weights, capture_attention
from finevln.fine.config import FineConfig
from finevln.fine.module import FineInference

torch.set_num_threads(1)


def _inputs(batch=2, slots=3, nv=10, hidden=16, text=8, feat=12, np_=9):
    g = torch.Generator().manual_seed(0)
    return dict(landmark_text=torch.randn(batch, slots, text, generator=g),
                landmark_valid=torch.tensor([[True, True, False], [True, False, False]]),
                visual_tokens=torch.randn(batch, nv, hidden, generator=g),
                frozen_features=torch.randn(batch, np_, feat, generator=g),
                current_boxes=torch.rand(batch, slots, 4, generator=g).sort(-1).values,
                current_boxes_valid=torch.tensor([[True, False, False], [False, False, False]]),
                visual_mask=torch.tensor([[True] * 10, [True] * 7 + [False] * 3]))


@pytest.mark.parametrize("width", [0, 8])
def test_tokens_are_bit_identical_with_and_without_capturing(width):
    torch.manual_seed(0)
    fine = FineInference(FineConfig(num_slots=3, oae_heads=2, qpool_heads=2, oae_width=width, qpool_width=width),
                         hidden_size=16, text_dim=8, feature_dim=12).eval()
    x = _inputs()
    plain = fine.make_tokens(**x)
    with capture_attention(fine) as weights:
        captured = fine.make_tokens(**x)
    after = fine.make_tokens(**x)  # the hooks are gone
    assert torch.equal(plain, captured) and torch.equal(plain, after)
    assert set(weights) == {"oae.block", "qpool.block"}
    oae, qpool = weights["oae.block"], weights["qpool.block"]
    assert oae.shape == (2, 2, 3, 10 + 1)  # (B, heads, S, Nv + l_t)
    assert qpool.shape == (2, 2, 1, 9)  # (B, heads, 1 query, Np)
    torch.testing.assert_close(oae.sum(-1), torch.ones(2, 2, 3))
    assert torch.all(oae[1, :, :, 7:10] == 0)  # padded visual tokens get no weight; l_t (last) is a real key
    assert not fine.oae.block._forward_hooks


def test_weights_are_the_ones_the_block_applies():
    torch.manual_seed(1)
    block = CrossAttentionBlock(dim=8, kv_dim=6, heads=1, mlp_ratio=1.0).eval()
    q, k = torch.randn(1, 2, 8), torch.randn(1, 5, 6)
    w = attention_weights(block, q, k)[0, 0]  # (Q, N)
    kv = block.kv_norm(k)
    v = torch.nn.functional.linear(kv, block.attn.v_proj_weight, block.attn.in_proj_bias[16:])
    attended = block.attn.out_proj(w @ v[0])
    g = q[0] + attended
    torch.testing.assert_close(block(q, k)[0], g + block.ffn(block.ffn_norm(g)))
