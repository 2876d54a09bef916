"""The instruction swap of ``finevln diagnose`` frame by frame: for each teacher-forced frame
of the input-reliance probe, the greedy action as given and with another frame's instruction
(``input_reliance(..., swaps=rows)``), written as JSON lines (``SWAPS_FILE`` in the diagnosis'
output directory) and read back by ``finevln eval --rerun`` (``finevln.viz.rollout``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from finevln.eval.frames import ACTIONS

def swap_rows(batch, shift: int, probs, swapped_probs) -> list[dict[str, Any]]:
    """One row per frame of ``batch`` for the instruction swap of ``input_reliance``: the frame
    (``episode_index``, ``step``: the expert's frame, teacher-forced), the expert action, the
    greedy action and its probabilities as given and with the instruction of the frame ``shift``
    rows away (``donor_*``)."""
    episode, step = batch.episode_index.view(-1).tolist(), batch.step_index.view(-1).tolist()
    donor = [(i - shift) % len(episode) for i in range(len(episode))]  # roll(shift): row i reads row i - shift
    return [{"episode_index": int(episode[i]), "step": int(step[i]), "expert": int(batch.action.view(-1)[i]),
             "action": int(probs[i].argmax()), "swapped": int(swapped_probs[i].argmax()),
             "donor_episode_index": int(episode[donor[i]]), "donor_step": int(step[donor[i]]),
             "p": [round(float(v), 5) for v in probs[i]], "p_swapped": [round(float(v), 5) for v in swapped_probs[i]]}
            for i in range(len(episode))]


def episode_ids_by_index(dataset) -> dict[int, str]:
    """{``episode_index`` of its samples: episode id} of a prepared store's dataset (the
    manifest's order, ``PreparedDataset.global_index``); empty for other datasets."""
    prepared = getattr(dataset, "prepared", dataset)
    index = getattr(prepared, "global_index", None)
    return {int(i): str(e) for e, i in index.items()} if isinstance(index, dict) else {}


#: the per-frame instruction-swap file ``diagnose`` writes into its output directory
SWAPS_FILE = "instruction_swap.jsonl"


def write_swaps(path: Path, rows: list[dict[str, Any]], dataset, split: str) -> Path:
    """``rows`` of ``swap_rows`` as JSON lines (atomic), with the episode ids and the split."""
    from finevln.core.io import atomic_write_text

    names = episode_ids_by_index(dataset)
    lines = []
    for r in rows:
        out = {"split": split, "episode_id": names.get(r["episode_index"], str(r["episode_index"])),
               "donor_episode_id": names.get(r["donor_episode_index"], str(r["donor_episode_index"])),
               "actions": list(ACTIONS), **r}
        lines.append(json.dumps(out) + "\n")
    atomic_write_text(path, "".join(lines))
    return path


def read_swaps(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """The rows of a ``write_swaps`` file by episode id, each episode's in step order."""
    from finevln.core.io import read_progress

    out: dict[str, list[dict[str, Any]]] = {}
    for row in read_progress(Path(path)):
        out.setdefault(str(row["episode_id"]), []).append(row)
    return {k: sorted(v, key=lambda r: int(r["step"])) for k, v in out.items()}
