import numpy as np
import pytest

from finevln.core.config import ConfigError, from_dict
from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions, episode_counterfactual_frames, heading_flip, simulator_redetect
from finevln.worldmodels import RolloutContext, SimulatorWorldModel, WorldModel, build_world_model
from finevln.prepare.targets import box_patches

from prep_helpers import F, L, R, ROUTE, S, ToyEnv, make_episode, record_demo


def test_heading_flip_table():
    assert heading_flip(L) == R and heading_flip(R) == L and heading_flip(S) == S
    assert heading_flip(F) == L and heading_flip(F, "right") == R


def test_counterfactual_actions_flip_the_last_two_and_shorten_at_the_end():
    actions = np.array([F] * 12 + [S])  # T = 12
    cfg = CounterfactualConfig(horizon=10, num_flipped=2)
    seq, keep_from = counterfactual_actions(actions, 0, cfg)
    # t_div = t + H - k + 1 = 9; only frame 10 (produced by action 9) is after it
    assert seq.tolist() == [F] * 8 + [L, L] and keep_from == 9
    seq, keep_from = counterfactual_actions(actions, 5, cfg)  # only 7 actions before STOP
    assert len(seq) == 7 and seq[-2:].tolist() == [L, L] and keep_from == 6 and S not in seq
    seq, keep_from = counterfactual_actions(actions, 11, cfg)  # one flipped action: nothing after t_div
    assert seq.tolist() == [L] and keep_from == 1
    seq, _ = counterfactual_actions(actions, 12, cfg)
    assert len(seq) == 0


def test_simulator_world_model_replays_bit_identically_and_branches():
    env = ToyEnv()
    ep = make_episode()
    demo = record_demo(env, ep)
    wm = SimulatorWorldModel(ToyEnv())
    assert isinstance(wm, WorldModel)
    # The demonstrated actions reproduce the demonstration's frames exactly.
    t = 3
    ctx = RolloutContext(ep, t, demo.actions[:t])
    same = wm.rollout(ctx, demo.actions[t : t + 6], keep_from=0)
    assert same.steps.tolist() == list(range(t + 1, t + 7))
    assert np.array_equal(same.rgb, demo.rgb[t + 1 : t + 7])
    # The flipped rollout keeps only frames after divergence and they differ from the demo.
    seq, keep_from = counterfactual_actions(demo.actions, t, CounterfactualConfig())
    cf = wm.rollout(ctx, seq, keep_from)
    t_div = t + len(seq) - 2 + 1  # the paper's t + H - k + 1
    assert cf.steps.tolist() == [t_div + 1]
    for i, s in enumerate(cf.steps):
        assert not np.array_equal(cf.rgb[i], demo.rgb[s])
    # Deterministic, whatever order anchors come in (cached states and fresh replays agree).
    later = wm.rollout(RolloutContext(ep, 9, demo.actions[:9]), *counterfactual_actions(demo.actions, 9, CounterfactualConfig()))
    again = wm.rollout(ctx, seq, keep_from)
    assert np.array_equal(again.rgb, cf.rgb) and np.array_equal(again.boxes, cf.boxes)
    fresh = SimulatorWorldModel(ToyEnv()).rollout(RolloutContext(ep, 9, demo.actions[:9]),
                                                   *counterfactual_actions(demo.actions, 9, CounterfactualConfig()))
    assert np.array_equal(fresh.rgb, later.rgb)


def _patches(boxes):
    return box_patches(boxes, (32, 32), (8, 8), 0.25)


def test_episode_counterfactuals_only_after_divergence_and_none_when_undetected():
    env = ToyEnv()
    demo = record_demo(env, make_episode())
    n = demo.num_frames
    cfg = CounterfactualConfig()
    slot = np.zeros(n, np.int32)
    positive = np.full(n, 5, np.int32)
    positive[-3:] = -1  # anchors without a positive get no rollout
    wm = SimulatorWorldModel(ToyEnv())
    out = episode_counterfactual_frames(demo.actions, demo.rgb, demo.episode, slot, positive, ["red box"], [11],
                                        wm, simulator_redetect, _patches, cfg)
    assert out.counts["anchor_without_positive"] == 3
    assert out.counts["rollouts"] == n - 3 - out.counts["no_future_actions"]
    assert out.counts["negatives"] == int((out.slot_index >= 0).sum()) == len(out.frames) > 0
    for t in range(n):
        seq, keep_from = counterfactual_actions(demo.actions, t, cfg)
        t_div = t + keep_from
        for k in range(cfg.max_negatives):
            if out.slot_index[t, k] >= 0:
                assert out.frame_step[t, k] > max(t, t_div)
                assert out.patch_mask[out.slot_index[t, k]].any()
    # The landmark is out of sight in every rollout frame: no negatives, counted.
    none = episode_counterfactual_frames(demo.actions, demo.rgb, demo.episode, slot, positive, ["green key"], [13],
                                         SimulatorWorldModel(ToyEnv()), simulator_redetect, _patches, cfg)
    assert none.counts["negatives"] == 0 and (none.slot_index == -1).all()
    rolled = 0  # post-divergence frames over all rollouts
    for t in range(n - 3):
        seq, keep_from = counterfactual_actions(demo.actions, t, cfg)
        rolled += len(seq) - keep_from
    assert none.counts["not_detected"] == rolled - none.counts["identical_to_demonstration"]
    assert none.patch_mask.shape == (0, 64)
    # Determinism of the whole episode.
    twice = episode_counterfactual_frames(demo.actions, demo.rgb, demo.episode, slot, positive, ["red box"], [11],
                                          SimulatorWorldModel(ToyEnv()), simulator_redetect, _patches, cfg)
    assert np.array_equal(twice.frames, out.frames) and np.array_equal(twice.slot_index, out.slot_index)


def test_identical_frames_are_dropped():
    # A rollout whose flipped action changes nothing (a no-op world) yields no negatives.
    class Frozen(ToyEnv):
        def step(self, action):
            self.steps += 1
            return self._obs()

    env = Frozen()
    demo = record_demo(env, make_episode())
    n = demo.num_frames
    out = episode_counterfactual_frames(demo.actions, demo.rgb, demo.episode, np.zeros(n, np.int32),
                                        np.zeros(n, np.int32), ["red box"], [11], SimulatorWorldModel(Frozen()),
                                        simulator_redetect, _patches, CounterfactualConfig())
    assert out.counts["negatives"] == 0 and out.counts["identical_to_demonstration"] > 0


def test_config_and_table_errors():
    with pytest.raises(ConfigError, match="counterfactual.num_flipped"):
        from_dict(CounterfactualConfig, {"horizon": 1, "num_flipped": 2}, "counterfactual")
    with pytest.raises(ConfigError, match="known world models"):
        build_world_model("nanowm")
    from finevln.prepare.pipeline import PrepareConfig

    assert PrepareConfig(world_model="none").world_model == "none"  # no world model: cross-episode negatives only
    with pytest.raises(ConfigError, match="prepare.world_model: 'nanowm' is unknown; known world models: learned, none, simulator"):
        from_dict(PrepareConfig, {"world_model": "nanowm"}, "prepare")
    with pytest.raises(TypeError, match="NavEnv with reset"):
        SimulatorWorldModel(object())
    with pytest.raises(ValueError, match="entity id"):
        simulator_redetect(SimulatorWorldModel(ToyEnv()).rollout(RolloutContext(make_episode(), 0, np.zeros(0)), np.array([F])),
                           "red box", None)


@pytest.mark.sim
def test_miniworld_world_model_branches_after_divergence(tmp_path):
    from finevln.prepare.detection import SimulatorDetector
    from finevln.prepare.pipeline import detector_redetect

    from prep_helpers import MW_ROUTE, miniworld_house

    env, episode, names = miniworld_house(tmp_path)
    demo = record_demo(env, episode, MW_ROUTE, names)
    wm = SimulatorWorldModel(env)  # the same env: one MiniWorld per process
    t = 4
    ctx = RolloutContext(episode, t, demo.actions[:t])
    same = wm.rollout(ctx, demo.actions[t : t + 8])
    assert np.array_equal(same.rgb, demo.rgb[t + 1 : t + 9])  # snapshot/restore replays bit-identically
    assert np.array_equal(same.boxes, demo.boxes[t + 1 : t + 9])
    n = demo.num_frames
    slot = np.zeros(n, np.int32)
    positive = np.zeros(n, np.int32)
    out = episode_counterfactual_frames(
        demo.actions, demo.rgb, episode, slot, positive, [names[0]], [None], wm,
        detector_redetect(SimulatorDetector(), demo), _patches, CounterfactualConfig())
    # every anchor but the last two rolls out (the last action is STOP; one action left cannot
    # reach a frame after t_div)
    assert out.counts["negatives"] > 0 and out.counts["rollouts"] == n - 2
    for step in range(n):
        _, keep_from = counterfactual_actions(demo.actions, step, CounterfactualConfig())
        for k in np.nonzero(out.slot_index[step] >= 0)[0]:
            assert out.frame_step[step, k] > step + keep_from
            assert not np.array_equal(out.frames[out.slot_index[step, k]], demo.rgb[out.frame_step[step, k]])


def test_env_factory_builds_the_env_at_the_demonstrations_resolution():
    demo = record_demo(ToyEnv((24, 40)), make_episode())
    made = []
    wm = SimulatorWorldModel(env_factory=lambda hw: made.append(hw) or ToyEnv(hw))
    roll = wm.rollout(RolloutContext(demo.episode, 2, demo.actions[:2], demo.rgb[2:3]), demo.actions[2:5])
    assert made == [(24, 40)] and np.array_equal(roll.rgb, demo.rgb[3:6])
    with pytest.raises(ValueError, match="context frames"):
        SimulatorWorldModel(env_factory=ToyEnv).rollout(RolloutContext(demo.episode, 0, demo.actions[:0]), demo.actions[:1])
