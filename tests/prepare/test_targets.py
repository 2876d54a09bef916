import numpy as np
import pytest

from finevln.core.config import ConfigError, from_dict
from finevln.prepare.targets import TargetConfig, box_patches, episode_targets, future_step, implicit_slots, pool_patches, reach_frames, select_future_frames


def _visible(n, frames):
    v = np.zeros((n, 1), bool)
    v[list(frames), 0] = True
    return v


def test_future_step_clamps_at_the_last_frame():
    assert future_step(0, 14, 10) == 10
    assert future_step(7, 14, 10) == 14
    assert future_step(14, 14, 10) == 14


def test_selection_uses_t_plus_then_the_nearest_later_visible_frame():
    v = _visible(15, [3, 12])  # T = 14
    chosen = select_future_frames(v, k=10)[:, 0]
    assert chosen[0] == 12  # t+ = 10 hidden -> nearest later visible frame
    assert chosen[2] == 12  # t+ = 12 visible -> t+ itself
    assert chosen[3] == -1  # t+ = 13, nothing visible at or after it
    assert chosen[14] == -1  # end of episode: t+ = T = 14 hidden
    # Never looks back before t+: frame 3 lies in (t, t+) for t = 0 but is not used.
    only_early = select_future_frames(_visible(15, [5]), k=10)[:, 0]
    assert (only_early == -1).all()
    # Clamp at T: the last frame supervises the final k steps when it shows the landmark.
    at_end = select_future_frames(_visible(15, [14]), k=10)[:, 0]
    assert (at_end == 14).all()
    # k = 0 uses the current frame when visible.
    assert select_future_frames(_visible(5, [2]), k=0)[:, 0].tolist() == [2, 2, 2, -1, -1]


def test_box_patches_coverage_rule():
    hw, grid = (32, 32), (8, 8)  # 4 x 4 px patches
    m = box_patches(np.array([0, 0, 8, 8.0]), hw, grid, 0.25)
    assert sorted(np.nonzero(m)[0]) == [0, 1, 8, 9]
    # A quarter of patch 0 covered: counts at 0.25, not at 0.5 -> then the argmax patch only.
    assert sorted(np.nonzero(box_patches(np.array([0, 0, 2, 2.0]), hw, grid, 0.25))[0]) == [0]
    half = box_patches(np.array([0, 0, 6, 4.0]), hw, grid, 0.6)  # patch 0 full, patch 1 half
    assert sorted(np.nonzero(half)[0]) == [0]
    # A tiny box straddling 4 patches covers each by 1/64: it still gets one patch.
    tiny = box_patches(np.array([3.5, 3.5, 4.5, 4.5]), hw, grid, 0.25)
    assert tiny.sum() == 1 and tiny[0]
    # Empty and off-image boxes get none; the result keeps the leading shape.
    assert not box_patches(np.array([5, 5, 5, 9.0]), hw, grid, 0.25).any()
    assert not box_patches(np.array([40, 40, 50, 50.0]), hw, grid, 0.25).any()
    assert box_patches(np.zeros((3, 2, 4)), hw, grid, 0.25).shape == (3, 2, 64)
    # Row-major order: a box in the bottom-right corner hits the last patch.
    assert box_patches(np.array([28, 28, 32, 32.0]), hw, grid, 0.5)[63]


def test_reach_frames_and_implicit_slot():
    n = 15
    v = np.zeros((n, 2), bool)
    v[0:6, 0] = True
    v[3:15, 1] = True
    reach = reach_frames(v, "last_visible")
    assert reach.tolist() == [5, 14]
    slot, after = implicit_slots(reach, n)
    assert slot[:5].tolist() == [0] * 5  # landmark 0 not yet reached
    assert slot[5:14].tolist() == [1] * 9  # landmark 0 reached at its last visible frame
    assert slot[14] == 1 and after[14] and not after[:14].any()  # all reached: the last one
    # Radius rule: reached when the agent comes within the radius.
    pos = np.zeros((n, 3))
    pos[:, 2] = -np.arange(n) * 0.5
    lm = np.array([[0, 0, -2.0], [0, 0, -6.0]])
    assert reach_frames(v, "radius", pos, lm, radius_m=1.0).tolist() == [2, 10]
    with pytest.raises(ValueError, match="positions"):
        reach_frames(v, "radius")


def test_episode_targets_and_skip_counts():
    n, hw = 15, (32, 32)
    boxes = np.zeros((n, 3, 4))
    vis = np.zeros((n, 3), bool)
    boxes[:, 0] = [0, 0, 8, 8]
    vis[0:6, 0] = True  # landmark 0 seen early only
    boxes[:, 1] = [16, 16, 24, 24]
    vis[12:15, 1] = True  # landmark 1 seen late
    # landmark 2 never detected
    cfg = TargetConfig(future_offset=10, max_slots=4, grid_hw=(8, 8))
    tg = episode_targets(boxes, vis, hw, cfg)
    assert tg.future_frame.shape == (n, 4) and tg.future_patch_mask.shape == (n, 4, 64)
    assert (tg.future_frame[:, 0] == -1).all()  # t+ >= 10 > 5
    assert tg.future_frame[0, 1] == 12 and tg.future_frame[2, 1] == 12 and tg.future_frame[5, 1] == 14
    assert (tg.future_frame[:, 2:] == -1).all()
    assert np.allclose(tg.future_box[0, 1], [0.5, 0.5, 0.75, 0.75])
    assert tg.future_patch_mask[0, 1].sum() == 4 and not tg.future_patch_mask[:, 0].any()
    assert tg.current_box_valid[:6, 0].all() and not tg.current_box_valid[6:, 0].any()
    assert tg.landmark_valid.tolist() == [True, True, True, False]
    st = tg.stats
    assert st.per_slot[0] == {"supervised": 0, "beyond_M": 0, "never_detected": 0, "not_visible_after_t_plus": n}
    assert st.per_slot[1]["supervised"] == 15 and st.per_slot[2]["never_detected"] == n
    assert st.per_slot[3]["beyond_M"] == n
    assert all(sum(d.values()) == n for d in st.per_slot)
    assert st.later_frame_used == 2  # t = 0, 1: t+ = 10, 11 hidden -> frame 12
    # j(i): landmark 0 until frame 5, then landmark 1 (landmark 2 is never visible: reached at -1).
    assert tg.implicit_slot[:5].tolist() == [0] * 5 and tg.implicit_slot[5:14].tolist() == [1] * 9
    assert tg.implicit_slot[14] == 1  # all reached: the last landmark ever seen, not the undetected one
    assert (tg.positive_frame[:5] == -1).all() and tg.positive_frame[5] == 14
    assert sum(st.implicit.values()) == n and st.implicit["positive"] == int((tg.positive_frame >= 0).sum())
    assert np.array_equal(tg.positive_patch_mask[5], tg.future_patch_mask[5, 1])


def test_more_landmarks_than_slots_and_no_landmark():
    n = 4
    boxes = np.tile(np.array([0, 0, 8, 8.0]), (n, 5, 1))
    vis = np.ones((n, 5), bool)
    tg = episode_targets(boxes, vis, (32, 32), TargetConfig(max_slots=2))
    assert tg.stats.landmarks_dropped_beyond_max_slots == 3 and tg.landmark_valid.tolist() == [True, True]
    empty = episode_targets(np.zeros((n, 0, 4)), np.zeros((n, 0), bool), (32, 32), TargetConfig(max_slots=2))
    assert empty.stats.instructions_without_landmark == 1
    assert empty.stats.implicit["no_landmark"] == n and (empty.implicit_slot == -1).all()
    assert empty.stats.per_slot[0]["beyond_M"] == n
    with pytest.raises(ValueError, match=r"\(T\+1, M, 4\)"):
        episode_targets(np.zeros((n, 2)), np.zeros((n, 2), bool), (32, 32), TargetConfig())


def test_pool_patches_is_a_masked_mean():
    f = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    m = np.array([[1, 0, 1, 0], [0, 0, 0, 0]], bool)
    y = pool_patches(f, m)
    assert np.allclose(y[0], (f[0, 0] + f[0, 2]) / 2) and np.allclose(y[1], 0)


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="targets.min_patch_coverage"):
        from_dict(TargetConfig, {"min_patch_coverage": 0}, "targets")
    with pytest.raises(ConfigError, match="targets.reach_rule"):
        from_dict(TargetConfig, {"reach_rule": "nearest"}, "targets")
