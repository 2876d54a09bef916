"""Instructions for routes: several templates, verb and connective synonyms, with and without
turn directions and doorway mentions, e.g. "Turn left, go through the doorway and walk past
the red box. Then stop next to the plant." or "Find the barrel, then the office chair."

Landmark nouns: by default only variants that keep the canonical name's head noun ("office
chair" -> "chair", "traffic cone" -> "cone"), so a name-matching detector still finds them;
``noun_synonyms="rich"`` adds free synonyms ("crate", "sphere", "potted plant") for parser
studies.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

import numpy as np

from finevln.core.config import Fraction
from finevln.envs.miniworld.env import wrap_angle
from finevln.envs.miniworld.routes import Route
from finevln.datasets.scenes import EntitySpec, SceneSpec

SAFE_NOUNS: dict[str, tuple[str, ...]] = {
    "box": ("{color} box",),
    "ball": ("{color} ball",),
    "barrel": ("barrel",),
    "cone": ("traffic cone", "cone"),
    "duckie": ("rubber duck", "duck"),
    "medkit": ("first-aid kit",),
    "office_chair": ("office chair", "chair"),
    "office_desk": ("desk",),
    "plant": ("plant",),
}
RICH_NOUNS: dict[str, tuple[str, ...]] = {
    "box": ("{color} crate", "{color} cube"),
    "ball": ("{color} sphere",),
    "barrel": ("drum",),
    "cone": ("orange cone",),
    "duckie": ("toy duck", "yellow duck"),
    "medkit": ("medkit", "first aid box"),
    "office_chair": ("swivel chair",),
    "office_desk": ("table", "office desk"),
    "plant": ("potted plant", "small tree"),
}
PASS_VERBS = ("walk past the {}", "go past the {}", "pass the {}", "walk by the {}", "head towards the {}",
              "continue to the {}", "go to the {}", "walk to the {}", "make your way to the {}")
STOP_VERBS = ("stop next to the {}", "stop by the {}", "wait next to the {}", "stop when you reach the {}",
              "stop in front of the {}", "stop near the {}")
STOP_ALONE = STOP_VERBS + ("go to the {} and stop there", "walk up to the {} and stop")  # no "and" before them
FIRST_EXCLUDED = ("continue to the {}",)
DOOR_ONE = ("go through the doorway", "walk through the door", "exit the room", "enter the next room",
            "go into the next room", "leave the room")
DOOR_MANY = ("go through {n} doorways", "walk through the next {n} rooms", "pass through {n} doors")
TURNS = {"left": ("turn left", "make a left", "go left"), "right": ("turn right", "make a right", "go right"),
         "around": ("turn around", "turn back")}
STRAIGHT = ("walk straight ahead", "go forward", "head straight")
CONNECT = (". ", ", then ", " and then ", ". Next, ", ". After that, ", ". Then ")
NUMBERS = {2: "two", 3: "three", 4: "four", 5: "five"}
LIST_OPEN = ("Find the {}", "Go to the {}", "Look for the {}", "Walk to the {}", "Head to the {}")
LIST_NEXT = (", then the {}", ", then to the {}", " and then the {}", ", after that the {}")
LIST_END_ONE = (".", " and stop there.", " and wait there.")


@dataclass(frozen=True)
class InstructionConfig:
    turn_prob: Fraction = 0.6  # share of step-by-step instructions that mention turn directions
    door_prob: Fraction = 0.7  # ... that mention doorways
    list_prob: Fraction = 0.25  # share in the terse "Find the A, then the B." style
    noun_synonyms: Literal["safe", "rich"] = "safe"  # "safe" (head noun kept) or "rich"


@dataclass(frozen=True)
class Instruction:
    text: str
    landmark_phrases: tuple[str, ...]  # the surface form used for each route landmark


def surface_name(entity: EntitySpec, rng: np.random.Generator, cfg: InstructionConfig) -> str:
    forms = list(SAFE_NOUNS[entity.category])
    if cfg.noun_synonyms == "rich":
        forms += RICH_NOUNS[entity.category]
    form = forms[int(rng.integers(len(forms)))]
    return form.format(color=entity.color) if "{color}" in form else form


def _pick(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[int(rng.integers(len(options)))]


def turn_word(relative: float) -> str:
    """'straight', 'left', 'right' or 'around' for a heading change (radians, + = left)."""
    deg = math.degrees(relative)
    if abs(deg) < 35:
        return "straight"
    if abs(deg) > 135:
        return "around"
    return "left" if deg > 0 else "right"


def leg_geometry(spec: SceneSpec, route: Route) -> list[dict]:
    """Per leg: the turn at its start (relative to the heading there) and doorways crossed."""
    out = []
    heading = route.start_yaw
    for leg in route.legs:
        seg = np.diff(leg, axis=0)
        seg = seg[np.linalg.norm(seg, axis=1) > 1e-6]
        if len(seg) == 0:
            out.append({"turn": "straight", "doors": 0})
            continue
        first = math.atan2(-seg[0, 1], seg[0, 0])
        rooms = []
        for a, b in zip(leg[:-1], leg[1:]):
            n = max(2, int(np.linalg.norm(b - a) / 0.2) + 1)
            for t in np.linspace(0, 1, n):
                r = spec.room_at(*(a * (1 - t) + b * t))
                if r is not None and (not rooms or rooms[-1] != r):
                    rooms.append(r)
        out.append({"turn": turn_word(wrap_angle(first - heading)), "doors": max(0, len(rooms) - 1)})
        heading = math.atan2(-seg[-1, 1], seg[-1, 0])
    return out


def make_instruction(spec: SceneSpec, route: Route, rng: np.random.Generator, cfg: InstructionConfig = InstructionConfig()) -> Instruction:
    names = [surface_name(spec.entity(i), rng, cfg) for i in route.landmark_ids]
    if rng.random() < cfg.list_prob:
        text = _pick(rng, LIST_OPEN).format(names[0])
        for n in names[1:]:
            text += _pick(rng, LIST_NEXT).format(n)
        text += _pick(rng, LIST_END_ONE) if len(names) == 1 else "."
        return Instruction(text, tuple(names))
    geometry = leg_geometry(spec, route)
    use_turns = rng.random() < cfg.turn_prob
    use_doors = rng.random() < cfg.door_prob
    clauses = []
    for k, (name, geo) in enumerate(zip(names, geometry)):
        parts = []
        if use_turns and geo["turn"] != "straight":
            parts.append(_pick(rng, TURNS[geo["turn"]]))
        elif use_turns and k == 0 and rng.random() < 0.5:
            parts.append(_pick(rng, STRAIGHT))
        if use_doors and geo["doors"] == 1:
            parts.append(_pick(rng, DOOR_ONE))
        elif use_doors and geo["doors"] > 1:
            parts.append(_pick(rng, DOOR_MANY).format(n=NUMBERS.get(geo["doors"], str(geo["doors"]))))
        last = k == len(names) - 1
        if last:
            verbs = STOP_VERBS if parts else STOP_ALONE
        else:
            verbs = tuple(v for v in PASS_VERBS if not (k == 0 and v in FIRST_EXCLUDED))
        parts.append(_pick(rng, verbs).format(name))
        clauses.append(", ".join(parts[:-1]) + " and " + parts[-1] if len(parts) > 1 else parts[0])
    text = clauses[0]
    for c in clauses[1:]:
        joint = _pick(rng, CONNECT)
        text += joint + (c[0].upper() + c[1:] if joint.endswith(". ") else c)  # a new sentence
    text = text[0].upper() + text[1:] + "."
    return Instruction(re.sub(r"\s+", " ", text), tuple(names))
