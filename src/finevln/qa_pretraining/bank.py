"""The question bank: view pairs rendered in a split's houses, their f_enc features, and the
grounding questions about them (``finevln.qa_pretraining.questions``), cached on disk.

A pair is (A, B): A at a random free pose (a quarter of them facing a doorway of the room,
so doorway questions are not nearly always "no"; with ``grounding.object_view_prob`` > 0 that
share of them with B facing a named entity of the room instead, so that exist / where questions are
not mostly about objects out of view), B after a turn of 15 or 30 degrees left or right,
or after a 0.25 m step forward ("none"), the two policy actions between consecutive frames.
B is the current frame; A sits in the last history slot when a question uses history.

``<data_root>/grounding_bank/<split>-<key>/`` holds ``bank.safetensors`` (features float16,
question ids, answers, types, pair index, history flags) and ``meta.json`` (per-type counts,
the questions that could not be asked, the key's inputs, the bank file's SHA-256, which
``load_bank`` checks). The key covers the split's scene
files, the vision tower, the tokenizer and the bank fields of the config, so a change to any
of them builds a new bank; an interrupted build leaves no partial file (atomic writes).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np
import torch

from finevln.core.config import config_hash
from finevln.core.errors import IntegrityError
from finevln.core.io import atomic_path, atomic_write_json, file_mismatch, read_json, sha256_file
from finevln.qa_pretraining.questions import ANSWERS, QUESTION_TYPES, TYPE_ANSWERS, PathOracle, Question, questions_for_pair

BANK_VERSION = 2
BANK_FILE, BANK_META = "bank.safetensors", "meta.json"
TURN_DEG = (15.0, 30.0)
DOOR_FACING_PROB = 0.25  # share of pairs whose A faces one of its room's doorways
OBJECT_JITTER_DEG = 20.0  # grounding.object_view_prob: B faces an entity to within this many degrees


def type_answer_mask() -> torch.Tensor:
    """(n_types, n_answers) bool: the answers each question type may give."""
    mask = torch.zeros(len(QUESTION_TYPES), len(ANSWERS), dtype=torch.bool)
    for i, q in enumerate(QUESTION_TYPES):
        for a in TYPE_ANSWERS[q]:
            mask[i, ANSWERS.index(a)] = True
    return mask


@dataclass
class GroundingBank:
    features: torch.Tensor  # (2P, Np, Df) float16: A of pair p at 2p, B at 2p + 1
    question_ids: torch.Tensor  # (Q, Lq) int64, right-padded with 0
    question_mask: torch.Tensor  # (Q, Lq) bool
    answers: torch.Tensor  # (Q,) int64 index into ANSWERS
    qtypes: torch.Tensor  # (Q,) int64 index into QUESTION_TYPES
    pairs: torch.Tensor  # (Q,) int64
    uses_history: torch.Tensor  # (Q,) bool
    meta: dict[str, Any]

    def __len__(self) -> int:
        return int(self.answers.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[-1])

    def batch(self, idx: torch.Tensor, history_frames: int, device: torch.device | str = "cpu") -> SimpleNamespace:
        """The questions ``idx`` as the small VLM's context inputs (the NavBatch fields
        ``SmallVLM.encode_context`` reads): question ids as the instruction, A in the last
        history slot where the question uses history, B as the current frame."""
        idx = idx.long()
        b = len(idx)
        pairs = self.pairs[idx]
        current = self.features[2 * pairs + 1].float()
        np_, df = current.shape[1:]
        history = torch.zeros(b, history_frames, np_, df)
        history_mask = torch.zeros(b, history_frames, dtype=torch.bool)
        if history_frames:
            use = self.uses_history[idx]
            history[use, -1] = self.features[2 * pairs[use]].float()
            history_mask[use, -1] = True
        ids, mask = self.question_ids[idx], self.question_mask[idx]
        width = max(1, int(mask.sum(1).max()))
        return SimpleNamespace(
            instruction_ids=ids[:, :width].to(device), instruction_mask=mask[:, :width].to(device),
            history_features=history.to(device), history_mask=history_mask.to(device),
            current_features=current.to(device), batch_size=b,
            answers=self.answers[idx].to(device), qtypes=self.qtypes[idx].to(device))


def _render_size(data_root: Path, default: int) -> tuple[int, int]:
    """The benchmark's frame size (``generate_config.json``), so bank views look like episodes'."""
    path = data_root / "generate_config.json"
    if path.is_file():
        cfg = json.loads(path.read_text()).get("config", {})
        return int(cfg.get("width", default)), int(cfg.get("height", default))
    return default, default


def split_scenes(data_root: str | Path, split: str) -> list[str]:
    from finevln.datasets.reader import open_dataset

    scenes = sorted({e.scene_id for e in open_dataset(data_root, split).episodes})
    if not scenes:
        raise ValueError(f"{data_root}: the {split} split has no episodes, so no houses to ask grounding questions about")
    return scenes


def bank_key(data_root: str | Path, split: str, fields: dict[str, Any], tower_hash: str, tokenizer: str) -> str:
    from finevln.encoders.vision.views import scene_keys

    return config_hash({"version": BANK_VERSION, "scenes": scene_keys(data_root, split_scenes(data_root, split)),
                        "split": split, "tower": tower_hash, "tokenizer": tokenizer, **fields})


def render_pairs(data_root: Path, scene_ids: list[str], n_pairs: int, seed: int, qtypes: tuple[str, ...],
                 min_pixels: int, progress: Callable[[int], None] | None = None,
                 object_view_prob: float = 0.0) -> tuple[np.ndarray, list[Question], dict[str, int]]:
    """``n_pairs`` view pairs spread over ``scene_ids`` and one question per type about each:
    (rgb (2P, H, W, 3) uint8, questions, per-type count of questions that could not be asked).

    ``object_view_prob``: the share of pairs whose B (the frame the questions are about) faces a
    named entity of its room (+-20 deg; any entity of the house when the room has none; A is B
    turned back by the pair's turn), so that ``exist`` / ``where`` are not mostly about objects
    out of view. 0 draws exactly the pairs of before the option existed."""
    from finevln.datasets.scenes import load_scene
    from finevln.envs.miniworld.views import semantic_from_ids, shared_renderer

    width, height = _render_size(data_root, 96)
    env = shared_renderer(width, height)
    rgb = np.zeros((2 * n_pairs, height, width, 3), np.uint8)
    questions: list[Question] = []
    missing: dict[str, int] = {}
    per_scene = [n_pairs // len(scene_ids) + (1 if i < n_pairs % len(scene_ids) else 0) for i in range(len(scene_ids))]
    p = 0
    for si, (scene, n) in enumerate(zip(scene_ids, per_scene)):
        if n == 0:
            continue
        spec = load_scene(data_root, scene)
        env.load_scene(spec)
        free = env.grid(margin=0.05)
        cells, res = free.free_cells(), free.resolution
        oracle = PathOracle(env.grid(), list(spec.entities))
        ents = sorted(spec.entities, key=lambda e: e.entity_id)
        ent_ids = np.array([e.entity_id for e in ents] + [-1], dtype=np.int64)
        categories = [e.category for e in ents]
        rng = np.random.default_rng([seed, si, BANK_VERSION])
        for _ in range(n):
            c = cells[int(rng.integers(len(cells)))] + rng.uniform(-res / 2, res / 2, size=2)
            yaw_a = float(rng.uniform(-math.pi, math.pi))
            room = spec.room_at(float(c[0]), float(c[1]))
            doors = [d for d in spec.doorways if room in (d.room_a, d.room_b)]
            if doors and rng.random() < DOOR_FACING_PROB:  # face a doorway of this room (+-25 deg)
                d = doors[int(rng.integers(len(doors)))]
                yaw_a = math.atan2(-(d.center[1] - c[1]), d.center[0] - c[0]) + math.radians(rng.uniform(-25, 25))
            turn = ("left", "right", "none")[int(rng.integers(3))]
            face = None  # B's heading when B faces a named entity (the questions are about B)
            if object_view_prob > 0 and ents and rng.random() < object_view_prob:
                mine = [e for e in ents if spec.room_at(float(e.position[0]), float(e.position[2])) == room]
                e = (mine or ents)[int(rng.integers(len(mine or ents)))]
                face = math.atan2(-(float(e.position[2]) - c[1]), float(e.position[0]) - c[0]) + math.radians(
                    rng.uniform(-OBJECT_JITTER_DEG, OBJECT_JITTER_DEG))
                if turn == "none":
                    yaw_a = face
            pos_b, yaw_b = np.array([c[0], 0.0, c[1]]), yaw_a
            if turn == "none":
                step = c + 0.25 * np.array([math.cos(yaw_a), -math.sin(yaw_a)])
                if free.is_free(*step):
                    pos_b = np.array([step[0], 0.0, step[1]])
            else:
                delta = math.radians(TURN_DEG[int(rng.integers(len(TURN_DEG)))])
                if face is not None:  # A is B turned back, so that B faces the entity
                    yaw_a = face - (delta if turn == "left" else -delta)
                yaw_b = yaw_a + (delta if turn == "left" else -delta)
            rgb[2 * p] = env.set_pose(np.array([c[0], 0.0, c[1]]), yaw_a).rgb
            rgb[2 * p + 1] = env.set_pose(pos_b, yaw_b).rgb
            _, index = semantic_from_ids(env.render_ids(), categories)
            instance = ent_ids[index]
            qs, miss = questions_for_pair(qtypes, spec, oracle, p, (float(pos_b[0]), float(pos_b[2]), yaw_b), turn,
                                          instance, rng, min_pixels)
            questions += qs
            for k, v in miss.items():
                missing[k] = missing.get(k, 0) + v
            p += 1
            if progress is not None:
                progress(1)
    return rgb, questions, missing


def build_bank(data_root: str | Path, split: str, *, n_pairs: int, seed: int, qtypes: tuple[str, ...], min_pixels: int,
               history_prob: float, tower: Any, tokenize: Callable[[str], list[int]], out_dir: Path,
               key_inputs: dict[str, Any], log: Callable[[str], None] = print, progress: bool = True,
               object_view_prob: float = 0.0) -> GroundingBank:
    from safetensors.torch import save_file
    from tqdm.auto import tqdm

    data_root = Path(data_root)
    scenes = split_scenes(data_root, split)
    log(f"grounding bank: rendering {n_pairs} view pairs in {len(scenes)} {split} houses")
    bar = tqdm(total=n_pairs, desc=f"grounding views ({split})", dynamic_ncols=True, disable=not progress)
    try:
        rgb, questions, missing = render_pairs(data_root, scenes, n_pairs, seed, qtypes, min_pixels, bar.update,
                                               object_view_prob=object_view_prob)
    finally:
        bar.close()
    asked = {q: sum(1 for x in questions if x.qtype == q) for q in qtypes}
    empty = [q for q in qtypes if asked[q] == 0]
    if empty:
        raise ValueError(f"{data_root} ({split}): no valid sample for question type(s) {', '.join(empty)} in "
                         f"{n_pairs} view pairs (could not be asked: {missing}); drop them from grounding.question_types")
    log(f"grounding bank: encoding {len(rgb)} frames with f_enc")
    features = tower.encode(rgb).to(torch.float16)
    ids = [tokenize(q.text) for q in questions]
    width = max(len(x) for x in ids)
    qids = torch.zeros(len(ids), width, dtype=torch.int64)
    qmask = torch.zeros(len(ids), width, dtype=torch.bool)
    for i, x in enumerate(ids):
        qids[i, : len(x)] = torch.tensor(x)
        qmask[i, : len(x)] = True
    rng = np.random.default_rng([seed, 7])
    tensors = {
        "features": features.contiguous(), "question_ids": qids, "question_mask": qmask,
        "answers": torch.tensor([q.answer_id for q in questions]),
        "qtypes": torch.tensor([QUESTION_TYPES.index(q.qtype) for q in questions]),
        "pairs": torch.tensor([q.pair for q in questions]),
        "uses_history": torch.tensor([q.qtype == "turn" or bool(rng.random() < history_prob) for q in questions]),
    }
    meta = {"version": BANK_VERSION, "split": split, "scenes": scenes, "pairs": n_pairs, "questions": len(questions),
            "asked": asked, "not_asked": missing, "key_inputs": key_inputs,
            "examples": {q: next(x.text + " -> " + x.answer for x in questions if x.qtype == q) for q in qtypes}}
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_dir / BANK_FILE) as tmp:
        save_file(tensors, str(tmp))
        meta["sha256"] = sha256_file(tmp)
    atomic_write_json(out_dir / BANK_META, meta)
    log(f"grounding bank: {len(questions)} questions ({asked}); could not be asked: {missing or 'none'}")
    return load_bank(out_dir)


def load_bank(path: str | Path) -> GroundingBank:
    """The bank in ``path``; ``IntegrityError`` if its file differs from the SHA-256 in its
    ``meta.json`` (or the bank predates it)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not (path / BANK_FILE).is_file() or not (path / BANK_META).is_file():
        raise FileNotFoundError(f"{path}: not a grounding bank (needs {BANK_FILE} and {BANK_META})")
    meta = read_json(path / BANK_META)
    problem = file_mismatch(path / BANK_FILE, {"sha256": meta.get("sha256")}, BANK_META)
    if problem:
        raise IntegrityError(f"{path / BANK_FILE}: {problem}; delete {path} and it is built again")
    return GroundingBank(meta=meta, **load_file(str(path / BANK_FILE)))
