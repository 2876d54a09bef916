"""What the policy reads as its instruction (``data.instruction`` of the experiment config), at
training and at test time alike:

- ``original``: the episode's instruction text;
- ``goal_code``: an explicit code of the goal entity instead, "Go to the <goal landmark>." (the
  last route landmark's name, unique within its house). Language grounding of the route is
  taken out: a policy that does not navigate from this code either is limited by navigation,
  not by reading (``docs/diagnosis.md``).
"""

from __future__ import annotations

import re
from typing import Any

INSTRUCTION_MODES = ("original", "goal_code")
_GOAL_CODE = re.compile(r"Go to the (\S(?:.*\S)?)\.")


def goal_code(episode: Any) -> str:
    """The goal-code instruction of ``episode`` (needs its ``landmark_names``, which the
    embedded benchmark records in route order, the goal last)."""
    names = tuple(getattr(episode, "landmark_names", ()) or ())
    if not names:
        raise ValueError(f"episode {getattr(episode, 'episode_id', '?')}: data.instruction=goal_code needs the goal "
                         "landmark's name (landmark_names), which this data set does not record (the embedded "
                         "benchmark of `finevln generate` does)")
    return f"Go to the {names[-1]}."


def parse_goal_code(text: str) -> str | None:
    """The goal landmark's name of a goal-code instruction ("Go to the <goal landmark>."), or
    None when ``text`` is not one. ``goal_code(e) == f"Go to the {parse_goal_code(goal_code(e))}."``
    for every episode: a served goal-code policy reads its robot's instruction through this."""
    m = _GOAL_CODE.fullmatch(text.strip())
    return m.group(1) if m else None


def instruction_text(mode: str, episode: Any) -> str:
    """What a policy with ``data.instruction=mode`` reads for ``episode``."""
    if mode == "original":
        return str(episode.instruction)
    if mode == "goal_code":
        return goal_code(episode)
    raise ValueError(f"data.instruction={mode!r} is unknown; known: {', '.join(INSTRUCTION_MODES)}")
