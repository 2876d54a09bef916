"""Token isolation: the mask's structure, and isolation through real multi-layer transformers
(torch's own layers and tiny random-weight Hugging Face Llama / Qwen2 models)."""

import pytest
import torch
from torch import nn

from finevln.fine.mask import for_multihead_attention, isolation_mask

from fine_reference import reference_isolation_mask

torch.set_num_threads(1)

S, LC, H = 3, 6, 32


def allowed(mask):
    return mask[:, 0] == 0


def test_structure_causal_with_padding():
    pad = torch.tensor([[1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 0, 0]], dtype=torch.bool)
    m = isolation_mask(pad, S, 1, isolate=True, causal=True)
    assert m.shape == (2, 1, LC + S + 1, LC + S + 1) and m.dtype == torch.float32
    a = allowed(m)
    blocked = m[:, 0][~a]
    assert torch.all(blocked == torch.finfo(torch.float32).min)
    # context rows: causal + padding, never FINE columns
    expect_ctx = torch.tril(torch.ones(LC, LC, dtype=torch.bool)) & pad[:, None, :]
    assert torch.equal(a[:, :LC, :LC], expect_ctx)
    assert not a[:, :LC, LC:].any()
    # FINE rows see every real context token (not pads) whatever the causal order
    assert torch.equal(a[:, LC:, :LC], pad[:, None, :].expand(-1, S + 1, -1))
    # explicit <-> explicit allowed, explicit <-> implicit blocked both ways, self allowed
    assert a[:, LC:LC + S, LC:LC + S].all()
    assert not a[:, LC:LC + S, LC + S].any()
    assert not a[:, LC + S, LC:LC + S].any()
    assert a[:, LC + S, LC + S].all()


def test_isolation_off_connects_all_fine_tokens():
    m = isolation_mask(torch.ones(1, LC, dtype=torch.bool), S, 1, isolate=False)
    assert allowed(m)[:, LC:, LC:].all()
    assert allowed(m)[:, :LC, :LC].all()  # bidirectional context
    assert not allowed(m)[:, :LC, LC:].any()


def test_four_d_float_context_is_copied_unchanged():
    ctx = torch.zeros(2, 1, LC, LC, dtype=torch.float64)
    ctx[:, :, :, -1] = float("-inf")  # last column is padding for everyone
    ctx[0, 0, 1, 2] = -0.5  # a soft bias stays as it is
    m = isolation_mask(ctx, S, 1)
    assert m.dtype == torch.float64
    assert torch.equal(m[:, :, :LC, :LC], ctx)
    assert not allowed(m)[:, LC:, LC - 1].any()  # pad column blocked for FINE rows
    assert allowed(m)[:, LC:, : LC - 1].all()
    b = isolation_mask(torch.ones(1, 1, LC, LC, dtype=torch.bool), S, 1, dtype=torch.bfloat16)
    assert b.dtype == torch.bfloat16 and allowed(b)[:, LC:, :LC].all()


def test_single_group_and_empty():
    assert allowed(isolation_mask(torch.ones(1, 4, dtype=torch.bool), 0, 1))[0, 4, 4]
    m = isolation_mask(torch.ones(1, 4, dtype=torch.bool), 0, 0, causal=True)
    assert m.shape == (1, 1, 4, 4) and torch.equal(allowed(m)[0], torch.ones(4, 4, dtype=torch.bool).tril())


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match=r"\(B, 1, Lc, Lc\)"):
        isolation_mask(torch.ones(2, 3, 4, 5), S, 1)
    with pytest.raises(ValueError, match="padding"):
        isolation_mask(torch.ones(2, 3, 4), S, 1)
    with pytest.raises(ValueError, match="causal"):
        isolation_mask(torch.zeros(1, 1, 4, 4), S, 1, causal=True)
    with pytest.raises(ValueError, match="floating"):
        isolation_mask(torch.ones(1, 4, dtype=torch.bool), S, 1, dtype=torch.int64)


def _inputs(seed=0, batch=2):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(batch, LC, H, generator=g)
    exp = torch.randn(batch, S, H, generator=g)
    imp = torch.randn(batch, 1, H, generator=g)
    pad = torch.ones(batch, LC, dtype=torch.bool)
    pad[1, -2:] = False
    return ctx, exp, imp, pad


def _check_isolation(run, causal):
    """run(x (B, L, H), mask (B, 1, L, L)) -> hidden (B, L, H)."""
    ctx, exp, imp, pad = _inputs()
    results = {}
    for isolate in (True, False):
        mask = isolation_mask(pad, S, 1, isolate=isolate, causal=causal)
        base = run(torch.cat([ctx, exp, imp], 1), mask)
        new_exp = run(torch.cat([ctx, exp + torch.randn_like(exp), imp], 1), mask)
        new_imp = run(torch.cat([ctx, exp, imp + torch.randn_like(imp)], 1), mask)
        ctx_pad = ctx.clone()
        ctx_pad[1, -2:] += 5.0  # only padded positions change
        new_pad = run(torch.cat([ctx_pad, exp, imp], 1), mask)
        results[isolate] = (base, new_exp, new_imp, new_pad)
        # context outputs never depend on FINE tokens, isolated or not
        torch.testing.assert_close(new_exp[:, :LC], base[:, :LC], atol=1e-6, rtol=0)
        torch.testing.assert_close(new_imp[:, :LC], base[:, :LC], atol=1e-6, rtol=0)
        # FINE outputs never read padding
        torch.testing.assert_close(new_pad[:, LC:], base[:, LC:], atol=1e-6, rtol=0)
    base, new_exp, new_imp, _ = results[True]
    torch.testing.assert_close(new_exp[:, -1], base[:, -1], atol=1e-6, rtol=0)  # imp unchanged
    torch.testing.assert_close(new_imp[:, LC:LC + S], base[:, LC:LC + S], atol=1e-6, rtol=0)  # exp unchanged
    base, new_exp, new_imp, _ = results[False]
    assert (new_exp[:, -1] - base[:, -1]).abs().max() > 1e-3  # without the mask both change
    assert (new_imp[:, LC:LC + S] - base[:, LC:LC + S]).abs().max() > 1e-3


@pytest.mark.parametrize("train_mode", [True, False])
def test_isolation_through_torch_transformer(train_mode):
    torch.manual_seed(0)
    heads = 4
    layer = nn.TransformerEncoderLayer(H, heads, 64, dropout=0.0, batch_first=True, norm_first=True)
    enc = nn.TransformerEncoder(layer, 3, enable_nested_tensor=False).train(train_mode)

    def run(x, mask):
        with torch.no_grad():
            return enc(x, mask=for_multihead_attention(mask, heads))

    _check_isolation(run, causal=False)


def test_isolation_through_sdpa_causal():
    torch.manual_seed(0)
    proj = nn.ModuleList(nn.Linear(H, 3 * H) for _ in range(2))

    def run(x, mask):
        with torch.no_grad():
            for p in proj:
                q, k, v = p(x).view(x.shape[0], x.shape[1], 3, 4, H // 4).permute(2, 0, 3, 1, 4)
                a = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
                x = x + a.transpose(1, 2).reshape(x.shape)
            return x

    _check_isolation(run, causal=True)


@pytest.mark.parametrize("family", ["llama", "qwen2"])
@pytest.mark.parametrize("attn", ["sdpa", "eager"])
def test_isolation_through_hf_model(family, attn):
    transformers = pytest.importorskip("transformers")
    torch.manual_seed(0)
    kw = dict(hidden_size=H, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
              num_key_value_heads=2, vocab_size=64, max_position_embeddings=64)
    if family == "llama":
        model = transformers.LlamaModel(transformers.LlamaConfig(**kw, attn_implementation=attn))
    else:
        model = transformers.Qwen2Model(transformers.Qwen2Config(**kw, attn_implementation=attn))
    model.eval()
    assert model.config._attn_implementation == attn

    def run(x, mask):
        with torch.no_grad():
            return model(inputs_embeds=x, attention_mask=mask, use_cache=False).last_hidden_state

    _check_isolation(run, causal=True)



@pytest.mark.parametrize("kind", ["padding", "padding_causal", "float4d", "bool4d"])
@pytest.mark.parametrize("isolate", [True, False])
@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
def test_the_mask_equals_the_reference_construction(kind, isolate, dtype):
    g = torch.Generator().manual_seed(0)
    pad = torch.rand(3, 7, generator=g) > 0.3
    pad[:, 0] = True
    if kind.startswith("padding"):
        ctx, causal = pad, kind.endswith("causal")
    else:
        from finevln.backbones.base import causal_context_mask

        causal = False
        ctx = causal_context_mask(pad)  # the embedded backbones' additive 4-D mask
        ctx[0, 0, 2, 1] = -0.25  # a soft bias is copied as it is
        if kind == "bool4d":
            ctx = ctx == 0
    got = isolation_mask(ctx, 4, 1, isolate=isolate, causal=causal, dtype=dtype)
    want = reference_isolation_mask(ctx, 4, 1, isolate=isolate, causal=causal, dtype=dtype)
    assert got.dtype == want.dtype and torch.equal(got, want)
