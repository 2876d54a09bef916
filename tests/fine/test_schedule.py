"""Eq. (total)'s two-phase schedule and the config switches behind every ablation."""

import pytest

from finevln.core.config import ConfigError, from_dict
from finevln.fine import FineConfig, loss_weights, uses_counterfactuals


def test_two_phase_weights():
    cfg = FineConfig()
    w = loss_weights(0, 100, cfg)
    assert (w.w_a, w.w_e, w.w_i, w.phase) == (0.3, 1.0, 1.0, 1)
    assert loss_weights(49, 100, cfg).phase == 1
    w = loss_weights(50, 100, cfg)
    assert (w.w_a, w.w_e, w.w_i, w.phase) == (1.0, 0.3, 0.3, 2)
    assert loss_weights(99, 100, cfg).phase == 2
    assert w.total(2.0, 10.0, 20.0) == pytest.approx(2.0 + 3.0 + 6.0)
    assert loss_weights(1, 3, cfg).phase == 1 and loss_weights(2, 3, cfg).phase == 2
    with pytest.raises(ValueError):
        loss_weights(0, 0, cfg)


@pytest.mark.parametrize("kw,w_e,w_i", [
    ({"method": "baseline"}, 0.0, 0.0),
    ({"method": "control"}, 0.0, 0.0),
    ({"method": "placebo"}, 1.0, 1.0),
    ({"explicit": False}, 0.0, 1.0),
    ({"implicit": False}, 1.0, 0.0),
])
def test_baselines_and_single_branch(kw, w_e, w_i):
    w = loss_weights(0, 10, FineConfig(**kw))
    assert (w.w_a, w.w_e, w.w_i) == (0.3, w_e, w_i)  # same run, same action schedule
    assert loss_weights(9, 10, FineConfig(**kw)).w_a == 1.0


def test_counterfactuals_only_in_phase_two():
    assert not uses_counterfactuals(1, FineConfig())
    assert uses_counterfactuals(2, FineConfig())
    assert not uses_counterfactuals(2, FineConfig(world_model_negatives=False))
    with pytest.raises(ValueError):
        uses_counterfactuals(3, FineConfig())


def test_token_counts():
    assert FineConfig().num_tokens == 11
    assert FineConfig(num_slots=2, implicit=False).num_tokens == 2
    assert FineConfig(explicit=False).num_tokens == 1
    assert FineConfig(method="baseline").num_tokens == 0
    assert FineConfig(method="control").num_tokens == 11  # the tokens and l_t stay, the aux heads go
    assert not FineConfig(method="control").trains_aux and FineConfig(method="placebo").trains_aux


@pytest.mark.parametrize("kw,field", [
    ({"num_slots": 0}, "num_slots"),
    ({"explicit": False, "implicit": False}, "fine.explicit: .*method=baseline"),
    ({"semantic_target": False, "geometric_target": False}, "semantic_target"),
    ({"temperature": 0.0}, "temperature"),
    ({"slot_init": "learned"}, "slot_init"),
    ({"sgad_width": 30, "sgad_heads": 4}, "sgad_heads"),
    ({"location_cue": "off"}, r"fine.location_cue: 'off' is not one of \['detector', 'none'\]"),
    ({"method": "ablation"}, "fine.method: 'ablation' is not one of"),
    ({"phase_split": 1.5}, r"fine.phase_split: must be in \[0, 1\]"),
    ({"target_projection": "mlp"}, "target_projection"),
])
def test_validation_says_what_to_fix(kw, field):
    with pytest.raises(ConfigError, match=field):
        from_dict(FineConfig, kw, "fine")


def test_from_dict_rejects_unknown_fields():
    cfg = from_dict(FineConfig, {"num_slots": "18", "slot_init": "random"})
    assert cfg.num_slots == 18 and cfg.slot_init == "random"
    with pytest.raises(ConfigError, match="known fields"):
        from_dict(FineConfig, {"num_slot": 2})
    # the experiment-named switches of before name what replaced them
    for old, new in (("enabled", "fine.method"), ("aux_weights_zero", "fine.method=control"),
                     ("shuffled_future", "fine.method=placebo"), ("box_dropout", "fine.location_cue=none")):
        with pytest.raises(ConfigError, match=f"fine.{old} is now {new}"):
            from_dict(FineConfig, {old: True}, "fine")
