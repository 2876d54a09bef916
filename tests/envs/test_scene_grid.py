"""Houses, scene specs and the occupancy grid (pure numpy, no renderer)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from finevln.core.config import ConfigError, from_dict
from finevln.envs.miniworld.grid import OccupancyGrid, polyline_length, smooth_path, wall_segments
from finevln.envs.miniworld.houses import HouseConfig, generate_house
from finevln.datasets.scenes import CATEGORIES, SceneSpec, load_scene, save_scene


def test_house_is_seeded_and_valid(small_house):
    again = generate_house("test_house", seed=7, cfg=HouseConfig(min_rooms=3, max_rooms=3, min_landmarks=5, max_landmarks=6))
    assert again == small_house
    other = generate_house("test_house", seed=8, cfg=HouseConfig(min_rooms=3, max_rooms=3, min_landmarks=5, max_landmarks=6))
    assert other != small_house
    assert len(small_house.rooms) == 3
    assert len(small_house.doorways) >= 2  # a spanning tree at least
    names = [e.name for e in small_house.entities]
    assert len(set(names)) == len(names), "entity names must be unique in a house"
    lm = small_house.landmarks()
    assert 5 <= len(lm) <= 6
    for d in small_house.entities:
        if d.role == "distractor":  # same category, another colour, as some landmark
            assert any(l.category == d.category and l.color != d.color for l in lm)


def test_houses_vary_in_size_and_textures():
    specs = [generate_house(f"h{s}", s) for s in range(6)]
    assert len({len(s.rooms) for s in specs}) >= 2
    assert len({r.wall_tex for s in specs for r in s.rooms}) >= 4
    for s in specs:
        assert 2 <= len(s.rooms) <= 5
        assert 4 <= len(s.landmarks()) <= 10
        for d in s.doorways:
            assert 1.2 - 1e-6 <= d.width <= 1.6 + 1e-6


def test_scene_json_round_trip(tmp_path, small_house):
    path = save_scene(tmp_path, small_house)
    assert path == tmp_path / "scenes" / "test_house.json"
    back = load_scene(tmp_path, "test_house")
    assert back == small_house
    with pytest.raises(FileNotFoundError, match="nope"):
        load_scene(tmp_path, "nope")
    bad = json.loads(path.read_text())
    del bad["rooms"]
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="test_house.json.*rooms"):
        load_scene(tmp_path, "test_house")


def test_scene_spec_rejects_bad_input(small_house):
    data = small_house.to_json()
    data["entities"][0]["category"] = "sofa"
    with pytest.raises(ValueError, match="unknown category 'sofa'"):
        SceneSpec.from_json(data)
    with pytest.raises(ValueError, match="no rooms"):
        SceneSpec("x", (), (), ())


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("min_rooms", 0, "needs rooms"),
        ("max_rooms", 1, "max_rooms"),
        ("door_width_min", 0.7, "door_width_min"),
        ("min_landmarks", 9, "more landmarks than fit|min_landmarks"),
        ("max_entities_per_room", 1, "more landmarks than fit"),
    ],
)
def test_house_config_errors_name_the_field(field, value, match):
    with pytest.raises(ConfigError, match=match):
        from_dict(HouseConfig, {field: value})


def test_wall_segments_leave_doorways_open(small_house):
    segs = wall_segments(small_house)
    for d in small_house.doorways:
        cx, cz = d.center
        dist = np.min([_seg_dist(np.array([cx, cz]), s) for s in segs])
        assert dist >= d.width / 2 - 1e-6


def _seg_dist(p, s):
    a, b = s
    t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t * (b - a)))


def test_grid_geodesics(small_house):
    grid = OccupancyGrid.build(small_house)
    assert grid.free.any()
    cells = grid.free_cells()
    # all free space is one component (the generator's guarantee)
    field = grid.distance_field(*cells[0])
    assert np.isfinite(field.dist[grid.free]).all()
    # geodesic >= Euclidean, and close to it within one room with no obstacle in between
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = cells[rng.integers(len(cells))], cells[rng.integers(len(cells))]
        f = grid.distance_field(*b)
        g = f(*a)
        assert g >= np.linalg.norm(a - b) - 1e-6
        if grid.segment_free(a, b):
            assert g <= np.linalg.norm(a - b) * 1.03 + 0.15
        path = smooth_path(grid, f.path_from(*a))
        assert abs(polyline_length(path) - g) <= 0.05 * g + 0.2
    # cells next to walls or entities are not free
    for e in small_house.entities:
        assert not grid.is_free(e.position[0], e.position[2])
    r = small_house.rooms[0]
    assert not grid.is_free(r.min_x + 0.2, r.center[1])


def test_categories_have_human_names():
    names = {c["name"] for c in CATEGORIES.values()}
    for expected in ("{color} box", "{color} ball", "office chair", "desk", "barrel", "traffic cone", "rubber duck", "first-aid kit", "plant"):
        assert expected in names
