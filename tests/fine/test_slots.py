"""Eq. (slots), the location token l_t, the OAE, and the box/patch geometry."""

import pytest
import torch

from finevln.fine.geometry import box_encoding_dim, patch_boxes, sinusoidal_box_encoding
from finevln.fine.implicit import QueryPool
from finevln.fine.slots import LandmarkSlots, LocationToken, ObjectAwareEncoder, pack_landmarks

torch.set_num_threads(1)


def test_slot_queries_follow_the_equation():
    torch.manual_seed(0)
    slots = LandmarkSlots(num_slots=4, text_dim=5, hidden=8)
    text = torch.randn(2, 4, 5)
    text[0, 3] = float("nan")  # an empty slot's text row may hold anything
    valid = torch.tensor([[True, True, True, False], [True, False, False, False]])
    q = slots(text, valid)
    c = slots.text_proj(torch.nan_to_num(text))
    for b in range(2):
        for j in range(4):
            mu = float(valid[b, j])
            want = mu * c[b, j] + slots.rank[j] + (1 - mu) * slots.empty
            torch.testing.assert_close(q[b, j], want)
    assert torch.isfinite(q).all()


def test_random_init_ignores_text_and_rank():
    slots = LandmarkSlots(3, 5, 8, init="random")
    a = slots(torch.randn(2, 3, 5), torch.ones(2, 3, dtype=torch.bool))
    b = slots(torch.randn(2, 3, 5), torch.zeros(2, 3, dtype=torch.bool))
    assert torch.equal(a, b)
    assert not hasattr(slots, "rank") and not hasattr(slots, "text_proj")
    with pytest.raises(ValueError, match="text_rank"):
        LandmarkSlots(3, 5, 8, init="bogus")


def test_pack_landmarks_keeps_first_s_in_mention_order():
    e = [torch.arange(15.0).view(5, 3), torch.ones(1, 3), torch.zeros(0, 3)]
    text, valid = pack_landmarks(e, num_slots=3)
    assert text.shape == (3, 3, 3)
    assert torch.equal(text[0], e[0][:3])  # M = 5 > S = 3: first three in order
    assert valid.tolist() == [[True] * 3, [True, False, False], [False] * 3]
    assert torch.equal(text[1, 1:], torch.zeros(2, 3))
    with pytest.raises(ValueError, match="instruction 1"):
        pack_landmarks([torch.ones(2, 3), torch.ones(2, 4)], 3, text_dim=3)


def test_location_token():
    torch.manual_seed(0)
    loc = LocationToken(hidden=8, num_freqs=4)
    boxes = torch.tensor([[[0.1, 0.2, 0.3, 0.4], [0.5, 0.5, 0.9, 0.8], [0.0, 0.0, 1.0, 1.0]]] * 2)
    valid = torch.tensor([[True, True, False], [False, False, False]])
    out = loc(boxes, valid)
    assert out.shape == (2, 1, 8)
    torch.testing.assert_close(out[1, 0], loc.no_box)  # no detection: the "no box" token
    assert not torch.allclose(out[0, 0], loc.no_box)
    # one shared token from all valid boxes, independent of their order
    swapped = loc(boxes[:, [1, 0, 2]], valid[:, [1, 0, 2]])
    torch.testing.assert_close(swapped, out)
    # the invalid box's coordinates do not matter
    other = boxes.clone()
    other[0, 2] = torch.tensor([0.3, 0.3, 0.4, 0.4])
    torch.testing.assert_close(loc(other, valid), out)
    torch.testing.assert_close(loc(boxes, valid, use_boxes=False), loc.no_box.expand(2, 1, 8))


def test_oae_grounds_slots_in_the_visual_tokens():
    torch.manual_seed(0)
    oae = ObjectAwareEncoder(num_slots=3, text_dim=5, hidden=16, heads=4, mlp_ratio=2.0, num_freqs=4)
    text, valid = torch.randn(2, 3, 5), torch.ones(2, 3, dtype=torch.bool)
    boxes, bvalid = torch.rand(2, 3, 4), torch.ones(2, 3, dtype=torch.bool)
    v = torch.randn(2, 7, 16)
    e = oae(text, valid, v, boxes, bvalid)
    assert e.shape == (2, 3, 16)
    assert not torch.allclose(oae(text, valid, torch.randn_like(v), boxes, bvalid), e)  # uses V_t
    # a visual token marked as padding does not matter
    vmask = torch.ones(2, 7, dtype=torch.bool)
    vmask[:, -1] = False
    v2 = v.clone()
    v2[:, -1] += 10.0
    torch.testing.assert_close(oae(text, valid, v2, boxes, bvalid, visual_mask=vmask),
                               oae(text, valid, v, boxes, bvalid, visual_mask=vmask))


def test_qpool_shape_and_dependence():
    qp = QueryPool(feature_dim=6, hidden=16, heads=4, mlp_ratio=1.0)
    x = torch.randn(3, 10, 6)
    out = qp(x)
    assert out.shape == (3, 1, 16)
    assert not torch.allclose(qp(x.flip(1) * 2), out)


def test_geometry():
    pb = patch_boxes((2, 3))
    assert pb.shape == (6, 4)
    torch.testing.assert_close(pb[4], torch.tensor([1 / 3, 0.5, 2 / 3, 1.0]))  # row 1, col 1
    pe = sinusoidal_box_encoding(torch.rand(2, 5, 4), 3)
    assert pe.shape == (2, 5, box_encoding_dim(3)) and pe.abs().max() <= 1
    with pytest.raises(ValueError, match="xyxy"):
        sinusoidal_box_encoding(torch.rand(2, 3), 3)
