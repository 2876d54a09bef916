"""VLN-CE metrics against hand-computed paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from finevln.eval import metrics as M

A = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
R = [[0, 0, 0], [2, 0, 0]]


def test_dtw_by_hand():
    # cost matrix rows a_i, cols r_j: [[0, 2], [1, 1], [2, 0]]; best warp 0 + 1 + 0 = 1
    assert M.dtw_exact(A, R) == pytest.approx(1.0)
    assert M.dtw_exact(R, R) == 0.0
    # a 3-4-5 triangle: one point against one point
    assert M.dtw_exact([[0, 0, 0]], [[3, 0, 4]]) == pytest.approx(5.0)
    # y counts too (3-D Euclidean)
    assert M.dtw_exact([[0, 1, 0]], [[0, 0, 0]]) == pytest.approx(1.0)


def test_ndtw_normalisation_and_moved_points_rule():
    assert M.ndtw(A, R, success_distance=3.0) == pytest.approx(math.exp(-1.0 / (2 * 3.0)))
    # turning in place repeats positions; VLN-CE appends a point only when it moved
    with_turns = [[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]]
    assert M.moved_points(with_turns).tolist() == A
    assert M.ndtw(with_turns, R, success_distance=3.0) == pytest.approx(math.exp(-1.0 / 6.0))
    # without the rule the repeated (1, 0, 0) would cost 1 each time
    assert M.dtw_exact(with_turns, R) == pytest.approx(3.0)
    # going back to an earlier position is a move and is kept
    assert len(M.moved_points([[0, 0, 0], [1, 0, 0], [0, 0, 0]])) == 3
    # the threshold sets the scale: |R| * d_th
    assert M.ndtw(A, R, success_distance=1.5) == pytest.approx(math.exp(-1.0 / 3.0))


def test_fastdtw_is_an_upper_bound_and_flagged():
    rng = np.random.default_rng(0)
    a, b = rng.random((40, 3)) * 5, rng.random((30, 3)) * 5
    exact = M.dtw_exact(a, b)
    assert M.dtw_fast(a, b) >= exact - 1e-9
    assert M.ndtw(a, b, 3.0, exact_dtw=False) <= M.ndtw(a, b, 3.0, exact_dtw=True) + 1e-12


def test_path_length_and_spl():
    path = [[0, 0, 0], [3, 0, 0], [3, 0, 0], [3, 0, 4]]
    assert M.path_length(path) == pytest.approx(7.0)
    assert M.spl(1.0, 4.0, 5.0) == pytest.approx(0.8)
    assert M.spl(1.0, 4.0, 3.0) == pytest.approx(1.0)  # shorter than d0 (grid geodesic) caps at 1
    assert M.spl(0.0, 4.0, 5.0) == 0.0
    assert M.spl(1.0, 0.0, 0.0) == 1.0


def test_episode_metrics_success_is_strict_and_needs_stop():
    path = [[0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]]
    ref = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    common = dict(agent_path=path, reference_path=ref, start_distance=2.0, success_distance=1.5)
    # ends exactly at the threshold: not a success (d < d_th), never within it either
    m = M.episode_metrics(distances_to_goal=[3.5, 2.5, 2.5, 1.5], called_stop=True, **common)
    assert m["SR"] == 0.0 and m["OS"] == 0.0 and m["SPL"] == 0.0 and m["sDTW"] == 0.0
    assert m["NE"] == 1.5
    assert m["nDTW"] == pytest.approx(1.0)  # the moved points equal the reference
    assert m["path_length"] == pytest.approx(2.0)
    # a hair inside: success, SPL = d0 / max(d0, L) = 2 / 2
    m = M.episode_metrics(distances_to_goal=[3.5, 2.5, 2.5, 1.5 - 1e-9], called_stop=True, **common)
    assert m["SR"] == 1.0 and m["OS"] == 1.0 and m["SPL"] == pytest.approx(1.0) and m["sDTW"] == pytest.approx(1.0)
    # same path without STOP (step limit): no success, but oracle success
    m = M.episode_metrics(distances_to_goal=[3.5, 2.5, 2.5, 1.4], called_stop=False, **common)
    assert m["SR"] == 0.0 and m["OS"] == 1.0
    # oracle success passed through and left: OS 1, SR 0 even with STOP
    m = M.episode_metrics(distances_to_goal=[3.5, 1.0, 2.0, 2.6], called_stop=True, **common)
    assert m["OS"] == 1.0 and m["SR"] == 0.0 and m["NE"] == 2.6


def test_detour_lowers_spl_and_ndtw_by_hand():
    ref = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    detour = [[0, 0, 0], [0, 0, 1], [1, 0, 1], [2, 0, 1], [2, 0, 0]]
    m = M.episode_metrics(detour, [2, 2.2, 1.4, 1.0, 0.0], ref, start_distance=2.0, called_stop=True, success_distance=3.0)
    assert m["path_length"] == pytest.approx(4.0)
    assert m["SPL"] == pytest.approx(0.5)
    # warp: (0,0,0)-r0 0, (0,0,1)-r0 1, (1,0,1)-r1 1, (2,0,1)-r2 1, (2,0,0)-r2 0  -> 3
    assert M.dtw_exact(detour, ref) == pytest.approx(3.0)
    assert m["nDTW"] == pytest.approx(math.exp(-3.0 / 9.0))
    assert m["sDTW"] == pytest.approx(m["nDTW"])


def test_aggregate_and_bad_input():
    rows = [{"SR": 1.0, "NE": 1.0}, {"SR": 0.0, "NE": 3.0}]
    agg = M.aggregate(rows, keys=("SR", "NE", "SPL"))
    assert agg["episodes"] == 2 and agg["SR"] == 0.5 and agg["NE"] == 2.0 and math.isnan(agg["SPL"])
    with pytest.raises(ValueError, match="agent_path"):
        M.episode_metrics([[0, 0]], [1.0], R, 1.0, True)
    with pytest.raises(ValueError, match="success_distance"):
        M.ndtw(A, R, success_distance=0.0)
    with pytest.raises(ValueError, match="distances_to_goal"):
        M.episode_metrics(A, [], R, 1.0, True)
