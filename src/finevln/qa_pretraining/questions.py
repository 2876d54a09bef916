"""Grounding questions about views of a house, answered from simulator ground truth.

The paper fine-tunes a VLM that already grounds words in images ("Backbone pretraining is
unchanged across budgets. Only the VLN fine-tuning set is subsampled", Sec. Experimental
Setup). The embedded backbones start from random weights, so this is their analogue of VLM
pretraining: questions a navigator needs, asked about a *pair* of views (a history frame A
and the current frame B, as the policy's context holds them), answered from the renderer's
instance map, the scene's geometry and the occupancy grid. Never from demonstrations.

Question types (``QUESTION_TYPES``) and their answers:

- ``exist``: "is there a red box in view?" -> yes / no (>= ``min_pixels`` of it in B);
- ``where``: "where is the red box?" -> left / centre / right (thirds of B's width, by the
  centroid of its pixels) / not_visible;
- ``direction``: "which way to the red box?" -> ahead / left / right / behind: the bearing of
  the first metre of the shortest path to it (the way a navigator should turn, doorways
  included), relative to B's heading: |b| < 30 deg ahead, > 135 deg behind;
- ``near``: "is the red box within 1.5 m?" -> yes / no (the success radius; centre distance);
- ``closer``: "which is closer, the red box or the plant?" -> first / second (shortest-path
  distance; pairs whose distances differ by less than 0.5 m are not asked);
- ``turn``: "which way did the view turn between these two frames?" -> left / right / none
  (from A's heading to B's; ``none`` pairs move 0.25 m forward instead);
- ``doorway``: "is there a doorway ahead?" -> yes / no: a doorway of B's room within 4 m whose
  centre lies within 25 deg of B's heading.

Every answer is one class of ``ANSWERS``; a type's valid answers are ``TYPE_ANSWERS[type]``
(the answer head's logits are masked to them).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

QUESTION_TYPES: tuple[str, ...] = ("exist", "where", "direction", "near", "closer", "turn", "doorway")
ANSWERS: tuple[str, ...] = ("yes", "no", "left", "centre", "right", "not_visible", "ahead", "behind", "first",
                            "second", "none")
TYPE_ANSWERS: dict[str, tuple[str, ...]] = {
    "exist": ("yes", "no"),
    "where": ("left", "centre", "right", "not_visible"),
    "direction": ("ahead", "left", "right", "behind"),
    "near": ("yes", "no"),
    "closer": ("first", "second"),
    "turn": ("left", "right", "none"),
    "doorway": ("yes", "no"),
}
TEMPLATES: dict[str, tuple[str, ...]] = {
    "exist": ("Is there a {a} in view?", "Can you see the {a}?", "Do you see a {a} right now?"),
    "where": ("Where is the {a}?", "Where in the view is the {a}?", "Where do you see the {a}?"),
    "direction": ("Which way to the {a}: ahead, left, right, or behind?", "Which way should you go to reach the {a}?",
                  "In which direction is the {a}?"),
    "near": ("Is the {a} within 1.5 m?", "Are you next to the {a}?", "Have you reached the {a}?"),
    "closer": ("Which is closer, the {a} or the {b}?", "Is the {a} or the {b} nearer?"),
    "turn": ("Which way did the view turn between these two frames?", "Did you turn left or right?",
             "Which way did you turn?"),
    "doorway": ("Is there a doorway ahead?", "Is there a door in front of you?", "Can you see a doorway ahead?"),
}
AHEAD_DEG, BEHIND_DEG = 30.0, 135.0
NEAR_M = 1.5
CLOSER_MARGIN_M = 0.5
DOOR_RANGE_M, DOOR_CONE_DEG = 4.0, 25.0


@dataclass(frozen=True)
class Question:
    qtype: str
    text: str
    answer: str
    pair: int  # index of the view pair (A = history frame, B = current frame) it is about

    @property
    def answer_id(self) -> int:
        return ANSWERS.index(self.answer)


def relative_bearing(dx: float, dz: float, yaw: float) -> float:
    """Bearing of the vector (dx, dz) relative to a heading ``yaw`` (radians, + = left):
    headings face (cos yaw, 0, -sin yaw), as everywhere in finevln."""
    return math.remainder(math.atan2(-dz, dx) - yaw, 2 * math.pi)


def direction_word(bearing: float) -> str:
    deg = math.degrees(bearing)
    if abs(deg) < AHEAD_DEG:
        return "ahead"
    if abs(deg) > BEHIND_DEG:
        return "behind"
    return "left" if deg > 0 else "right"


def where_word(columns: np.ndarray, width: int) -> str:
    """left / centre / right by the centroid column of the entity's pixels (thirds of the width)."""
    c = float(columns.mean()) / width
    return "left" if c < 1 / 3 else ("right" if c > 2 / 3 else "centre")


def doorway_ahead(spec: Any, x: float, z: float, yaw: float) -> bool:
    room = spec.room_at(x, z)
    for d in spec.doorways:
        if room is not None and room not in (d.room_a, d.room_b):
            continue
        cx, cz = d.center
        dist = math.hypot(cx - x, cz - z)
        if dist <= DOOR_RANGE_M and abs(math.degrees(relative_bearing(cx - x, cz - z, yaw))) <= DOOR_CONE_DEG:
            return True
    return False


class PathOracle:
    """Shortest-path distance and first-metre direction from a point to each entity (one
    distance field per entity, built lazily, on the scene's occupancy grid)."""

    def __init__(self, grid: Any, entities: list[Any]) -> None:
        self.grid = grid
        self.entities = {e.entity_id: e for e in entities}
        self._fields: dict[int, Any] = {}

    def _field(self, entity_id: int) -> Any:
        if entity_id not in self._fields:
            e = self.entities[entity_id]
            self._fields[entity_id] = self.grid.distance_field(e.position[0], e.position[2])
        return self._fields[entity_id]

    def distance(self, entity_id: int, x: float, z: float) -> float:
        return float(self._field(entity_id)(x, z))

    def direction(self, entity_id: int, x: float, z: float, yaw: float) -> str | None:
        e = self.entities[entity_id]
        try:
            path = self._field(entity_id).path_from(x, z)
        except ValueError:
            return None
        seg = np.diff(path, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        if lengths.sum() < 1e-6:
            target = np.array([e.position[0], e.position[2]])
        else:  # the point one metre along the path (or its end)
            cum = np.cumsum(lengths)
            k = int(np.searchsorted(cum, min(1.0, cum[-1])))
            k = min(k, len(seg) - 1)
            before = cum[k] - lengths[k]
            t = (min(1.0, cum[-1]) - before) / max(lengths[k], 1e-9)
            target = path[k] + seg[k] * t
        return direction_word(relative_bearing(target[0] - x, target[1] - z, yaw))


def questions_for_pair(qtypes: tuple[str, ...], spec: Any, oracle: PathOracle, pair: int, pose_b: tuple[float, float, float],
                       turn_answer: str, instance_b: np.ndarray, rng: np.random.Generator,
                       min_pixels: int = 20) -> tuple[list[Question], dict[str, int]]:
    """One question of each type in ``qtypes`` about the view pair ``pair`` (B at ``pose_b`` =
    (x, z, yaw) with its instance map ``instance_b`` (H, W) entity ids, -1 elsewhere).

    Returns the questions and, per type, how many could not be asked (no valid sample: e.g. a
    house with one entity has no ``closer`` pair); the caller counts and reports them."""
    x, z, yaw = pose_b
    ents = sorted(spec.entities, key=lambda e: e.entity_id)
    names: dict[str, list[int]] = {}
    for e in ents:
        names.setdefault(e.name, []).append(e.entity_id)
    ids, counts = np.unique(instance_b[instance_b >= 0], return_counts=True)
    pixels = dict(zip(ids.tolist(), counts.tolist()))
    visible = {n for n, eids in names.items() if sum(pixels.get(i, 0) for i in eids) >= min_pixels}
    unique = [e for e in ents if len(names[e.name]) == 1]  # geometry questions need one referent
    out: list[Question] = []
    missing: Counter[str] = Counter()

    def ask(qtype: str, answer: str, **slots: str) -> None:
        template = TEMPLATES[qtype][int(rng.integers(len(TEMPLATES[qtype])))]
        out.append(Question(qtype, template.format(**slots), answer, pair))

    def pick(seq: list) -> Any:
        return seq[int(rng.integers(len(seq)))]

    for qtype in qtypes:
        if qtype in ("exist", "where"):
            # half the questions about a visible entity (when there is one), half about one not in view
            shown, hidden = sorted(visible), sorted(set(names) - visible)
            pool = shown if shown and (not hidden or rng.random() < 0.5) else hidden
            if not pool:
                missing[qtype] += 1
                continue
            name = pick(pool)
            if qtype == "exist":
                ask(qtype, "yes" if name in visible else "no", a=name)
            else:
                if name in visible:
                    cols = np.nonzero(np.isin(instance_b, names[name]))[1]
                    ask(qtype, where_word(cols, instance_b.shape[1]), a=name)
                else:
                    ask(qtype, "not_visible", a=name)
        elif qtype == "direction":
            if not unique:
                missing[qtype] += 1
                continue
            e = pick(unique)
            word = oracle.direction(e.entity_id, x, z, yaw)
            if word is None:
                missing[qtype] += 1
                continue
            ask(qtype, word, a=e.name)
        elif qtype == "near":
            if not unique:
                missing[qtype] += 1
                continue
            dists = [(math.hypot(e.position[0] - x, e.position[2] - z), e) for e in unique]
            near = [e for d, e in dists if d <= NEAR_M]
            # oversample the rare "yes": the nearest entity half the time
            e = min(dists, key=lambda t: t[0])[1] if rng.random() < 0.5 else pick(unique)
            ask(qtype, "yes" if e in near else "no", a=e.name)
        elif qtype == "closer":
            cand = [(oracle.distance(e.entity_id, x, z), e) for e in unique]
            cand = [(d, e) for d, e in cand if math.isfinite(d)]
            pairs = [(i, j) for i in range(len(cand)) for j in range(len(cand))
                     if i != j and abs(cand[i][0] - cand[j][0]) >= CLOSER_MARGIN_M]
            if not pairs:
                missing[qtype] += 1
                continue
            i, j = pick(pairs)
            ask(qtype, "first" if cand[i][0] < cand[j][0] else "second", a=cand[i][1].name, b=cand[j][1].name)
        elif qtype == "turn":
            ask(qtype, turn_answer)
        elif qtype == "doorway":
            ask(qtype, "yes" if doorway_ahead(spec, x, z, yaw) else "no")
        else:
            raise ValueError(f"unknown question type {qtype!r}; known: {', '.join(QUESTION_TYPES)}")
    return out, dict(missing)
