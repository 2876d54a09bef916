"""Random semantic views for the vision tower, the top-down drawing and ``finevln show``."""

from __future__ import annotations

import numpy as np
import pytest

from finevln.datasets.scenes import CATEGORIES
from finevln.envs.miniworld.views import NUM_SEMANTIC_CLASSES, SEMANTIC_CLASSES, sample_random_views


def test_class_table():
    assert SEMANTIC_CLASSES[:3] == ("floor", "wall", "ceiling")
    assert SEMANTIC_CLASSES[3:] == tuple(CATEGORIES)
    assert NUM_SEMANTIC_CLASSES == 3 + len(CATEGORIES)


@pytest.mark.sim
def test_random_views(small_house):
    views = sample_random_views(small_house, n=6, seed=1, width=48, height=40)
    assert views["rgb"].shape == (6, 40, 48, 3) and views["rgb"].dtype == np.uint8
    assert views["depth"].shape == (6, 40, 48) and views["depth"].dtype == np.float32
    assert views["semantic"].shape == (6, 40, 48) and views["semantic"].dtype == np.int64
    sem, inst = views["semantic"], views["instance"]
    assert sem.min() >= 0 and sem.max() < NUM_SEMANTIC_CLASSES
    assert (views["depth"] > 0.04).all()
    # camera pitch 0: floor only below the horizon (row H / 2), ceiling only above it
    rows = np.arange(40)[None, :, None] + 0.5
    assert (sem == 0).any() and (sem == 2).any()
    assert ((np.broadcast_to(rows, sem.shape)[sem == 0]) > 20).all()
    assert ((np.broadcast_to(rows, sem.shape)[sem == 2]) < 20).all()
    # instance pixels carry their entity's category, and background has no instance
    cat = {e.entity_id: SEMANTIC_CLASSES.index(e.category) for e in small_house.entities}
    for eid in np.unique(inst[inst >= 0]):
        assert (sem[inst == eid] == cat[int(eid)]).all()
    assert (inst[sem < 3] == -1).all()
    # seeded
    again = sample_random_views(small_house, n=6, seed=1, width=48, height=40)
    assert np.array_equal(again["rgb"], views["rgb"]) and np.array_equal(again["semantic"], sem)
    other = sample_random_views(small_house, n=6, seed=2, width=48, height=40)
    assert not np.array_equal(other["positions"], views["positions"])


def test_topdown_draws_rooms_landmarks_and_paths(small_house):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from finevln.envs.miniworld.topdown import draw_topdown

    fig, ax = plt.subplots()
    lm = [e.entity_id for e in small_house.landmarks()[:2]]
    path = [[1.0, 0.0, 1.0], [2.0, 0.0, 2.0]]
    draw_topdown(ax, small_house, reference_path=path, start=path[0], start_yaw=0.3, goal=path[-1], success_distance=1.5,
                 landmark_ids=lm, agent_paths={"agent": path}, markers=[(path[0], "0")])
    texts = [t.get_text() for t in ax.texts]
    names = {e.entity_id: e.name for e in small_house.entities}
    assert f"1. {names[lm[0]]}" in texts and f"2. {names[lm[1]]}" in texts
    labels = [line.get_label() for line in ax.lines]
    assert "reference path" in labels and "agent" in labels and "start" in labels and "goal" in labels
    min_x, max_x, min_z, max_z = small_house.bounds
    assert ax.get_ylim()[0] > ax.get_ylim()[1]  # z grows downwards
    plt.close(fig)
