"""The cross-attention block: ``capture_attention`` exposes the OAE's slot attention over
[V_t; l_t] and QPool's over X_t without changing the computation (bit-identical tokens with and
without capturing), and ``cross_attention`` (W_k folded into the queries, W_v after the weighted
sum) gives what the ``nn.MultiheadAttention`` call it stands for gives: the same output and the
same gradients for every input and parameter, up to float rounding (same process; nothing
compared across machines)."""

import pytest
import torch
from torch import nn

from finevln.fine.blocks import CrossAttentionBlock, attention_weights, capture_attention, cross_attention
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


def module_path(attn, queries, keys, pad=None):
    """The reference: torch's own multi-head attention over keys = values."""
    return attn(queries, keys, keys, key_padding_mask=pad, need_weights=False)[0]


def grads(out, upstream, tensors):
    return torch.autograd.grad((out * upstream).sum(), tensors, allow_unused=True)


def close(a, b):
    if a is None or b is None:
        return a is None and b is None or float((a if a is not None else b).abs().max()) < 1e-5
    return torch.allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("embed,kdim,heads,nq,nk,shared,padded", [
    (32, 32, 4, 5, 13, False, True),   # the OAE: slots over [V_t; l_t], some keys padding
    (32, 24, 4, 1, 9, True, False),    # QPool: one learned query (expanded over the batch), keys of their own width
    (16, 40, 2, 3, 7, False, False),   # a bottleneck: keys wider than the attention
])
def test_same_output_and_gradients_as_multihead_attention(embed, kdim, heads, nq, nk, shared, padded):
    torch.manual_seed(0)
    attn = nn.MultiheadAttention(embed, heads, kdim=kdim, vdim=kdim, batch_first=True)
    with torch.no_grad():  # non-zero biases: the folded path must place each one right
        attn.in_proj_bias.normal_()
        attn.out_proj.bias.normal_()
    b = 6
    q_leaf = torch.randn(1 if shared else b, nq, embed, requires_grad=True)
    queries = q_leaf.expand(b, -1, -1) if shared else q_leaf
    keys = torch.randn(b, nk, kdim, requires_grad=True)
    pad = None
    if padded:
        pad = torch.rand(b, nk) < 0.4
        pad[:, -1] = False  # the location token l_t is never padding
    ref, new = module_path(attn, queries, keys, pad), cross_attention(attn, queries, keys, pad)
    assert new.shape == ref.shape and torch.allclose(new, ref, rtol=1e-4, atol=1e-5)
    upstream = torch.randn_like(ref)
    tensors = [q_leaf, keys, *attn.parameters()]
    for a, c in zip(grads(ref, upstream, tensors), grads(new, upstream, tensors)):
        assert close(a, c)


def test_the_key_bias_gets_exactly_zero_gradient():
    """q.b_k is the same for every key of a query: the softmax removes it, so the folded path
    never forms it (the module's own path gives rounding noise there)."""
    torch.manual_seed(1)
    attn = nn.MultiheadAttention(8, 2, batch_first=True)
    out = cross_attention(attn, torch.randn(3, 2, 8), torch.randn(3, 5, 8))
    out.sum().backward()
    assert torch.equal(attn.in_proj_bias.grad[8:16], torch.zeros(8))
    assert attn.in_proj_bias.grad[:8].abs().sum() > 0 and attn.in_proj_bias.grad[16:].abs().sum() > 0


@pytest.mark.parametrize("width", [0, 8])
def test_the_block_with_a_learned_query_matches_the_module_path(width, monkeypatch):
    """A CrossAttentionBlock (full width and bottleneck) gives what it gave through
    ``nn.MultiheadAttention``; a learned query expanded over the batch is projected once."""
    import finevln.fine.blocks as blocks

    torch.manual_seed(2)
    block = CrossAttentionBlock(16, 12, 4, 2.0, width)
    query = torch.randn(1, 1, 16, requires_grad=True)
    keys = torch.randn(5, 9, 12)
    outs = []
    for fn in (blocks.cross_attention, module_path):
        monkeypatch.setattr(blocks, "cross_attention", fn)
        block.zero_grad()
        out = block(query.expand(5, -1, -1), keys)
        out.square().sum().backward()
        outs.append((out.detach(), [p.grad.clone() for p in block.parameters()]))
    assert torch.allclose(outs[0][0], outs[1][0], rtol=1e-4, atol=1e-5)
    assert all(close(a, c) for a, c in zip(outs[0][1], outs[1][1]))


def test_attention_dropout_in_training_takes_the_module_path():
    torch.manual_seed(3)
    attn = nn.MultiheadAttention(8, 2, dropout=0.5, batch_first=True).train()
    q, k = torch.randn(2, 3, 8), torch.randn(2, 4, 8)
    torch.manual_seed(4)
    a = cross_attention(attn, q, k)
    torch.manual_seed(4)
    assert torch.equal(a, module_path(attn, q, k))
