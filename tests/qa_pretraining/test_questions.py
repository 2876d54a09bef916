"""Grounding questions are answered from the scene's ground truth with finevln's conventions
(yaw faces (cos yaw, 0, -sin yaw), + = left), and every answer is one its type may give."""

import math

import numpy as np
import pytest

from finevln.qa_pretraining.questions import (QUESTION_TYPES, TYPE_ANSWERS, PathOracle, direction_word, doorway_ahead,
                                         questions_for_pair, relative_bearing, where_word)


def test_bearing_convention():
    assert relative_bearing(1.0, 0.0, 0.0) == pytest.approx(0.0)  # yaw 0 faces +x
    assert relative_bearing(0.0, -1.0, 0.0) == pytest.approx(math.pi / 2)  # -z is to the left at yaw 0
    assert direction_word(relative_bearing(0.0, -1.0, 0.0)) == "left"
    assert direction_word(relative_bearing(0.0, 1.0, 0.0)) == "right"
    assert direction_word(relative_bearing(-1.0, 0.0, 0.0)) == "behind"
    assert direction_word(relative_bearing(1.0, 0.1, 0.0)) == "ahead"
    assert where_word(np.array([2, 3]), 30) == "left" and where_word(np.array([15]), 30) == "centre"
    assert where_word(np.array([28]), 30) == "right"


@pytest.fixture(scope="module")
def house():
    from finevln.envs.miniworld.grid import OccupancyGrid
    from finevln.envs.miniworld.houses import generate_house

    spec = generate_house("q0", 5)
    return spec, PathOracle(OccupancyGrid.build(spec), list(spec.entities))


def test_answers_follow_the_geometry(house):
    spec, oracle = house
    e = sorted(spec.entities, key=lambda e: e.entity_id)[0]
    x, z = e.position[0] - 1.0, e.position[2]  # 1 m on the -x side of the entity, facing +x
    inst = np.full((32, 32), -1)
    inst[10:20, 14:18] = e.entity_id  # in view, centre
    rng = np.random.default_rng(0)
    qs, missing = questions_for_pair(QUESTION_TYPES, spec, oracle, 0, (x, z, 0.0), "left", inst, rng)
    by = {q.qtype: q for q in qs}
    assert set(by) | set(missing) == set(QUESTION_TYPES)
    for q in qs:
        assert q.answer in TYPE_ANSWERS[q.qtype], q
    assert by["turn"].answer == "left"
    if e.name in by["where"].text:
        assert by["where"].answer == "centre"
    # facing it from 1 m: if asked about this entity, it is near and ahead (unless the grid path bends)
    if e.name in by["near"].text:
        assert by["near"].answer == "yes"


def test_doorway_ahead_looks_at_the_rooms_doorways(house):
    spec, _ = house
    d = spec.doorways[0]
    room = spec.rooms[d.room_a]
    cx, cz = d.center
    # stand 1.5 m inside room_a from the doorway, facing it
    px, pz = (room.min_x + room.max_x) / 2, (room.min_z + room.max_z) / 2
    dx, dz = cx - px, cz - pz
    norm = math.hypot(dx, dz)
    sx, sz = cx - 1.5 * dx / norm, cz - 1.5 * dz / norm
    yaw = math.atan2(-(cz - sz), cx - sx)
    assert doorway_ahead(spec, sx, sz, yaw)
    assert not doorway_ahead(spec, sx, sz, yaw + math.pi) or len(spec.doorways) > 1


def test_unknown_type_is_refused(house):
    spec, oracle = house
    with pytest.raises(ValueError, match="unknown question type 'colour'"):
        questions_for_pair(("colour",), spec, oracle, 0, (0.0, 0.0, 0.0), "none", np.full((8, 8), -1),
                           np.random.default_rng(0))
