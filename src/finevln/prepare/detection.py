"""Detectors: the box of each landmark phrase in a frame (the B_t of the location cue and the
future-box regions B_{t+, j}; Sec. "Ordered landmark token construction").

``Detector.detect(frame, phrases) -> list[Box | None]``: one entry per phrase, in order,
``None`` where the phrase is not found. ``detect_batch(frames, phrases)`` does the same for
many frames of one episode (the landmark list is per episode).

A ``DetectionFrame`` carries what either kind of detector needs: the simulator's
occlusion-tested instance boxes (``SimulatorDetector``, the embedded benchmark) or the RGB
image (``GroundingDinoDetector``, real data). Build one from a demonstration frame, an env
``Observation`` or a bare image.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from finevln.core.config import ConfigError, Fraction, OneOf, PosInt
from finevln.core.episodes import Demonstration
from finevln.prepare.parsing import head_noun, normalize_phrase
from finevln.core.actions import Observation


@dataclass(frozen=True)
class Box:
    """Pixel box, xyxy (x0 <= x1, y0 <= y1) in the frame's own resolution."""

    x0: float
    y0: float
    x1: float
    y1: float
    score: float = 1.0  # detector confidence (1.0 for simulator boxes)
    sources: tuple[int, ...] = ()  # entity ids (simulator) or query indices (Grounding DINO)

    @property
    def area(self) -> float:
        return max(self.x1 - self.x0, 0.0) * max(self.y1 - self.y0, 0.0)

    def as_array(self) -> np.ndarray:  # (4,) float32 xyxy
        return np.array([self.x0, self.y0, self.x1, self.y1], dtype=np.float32)

    @staticmethod
    def union(boxes: Sequence["Box"]) -> "Box":
        return Box(
            min(b.x0 for b in boxes),
            min(b.y0 for b in boxes),
            max(b.x1 for b in boxes),
            max(b.y1 for b in boxes),
            score=max(b.score for b in boxes),
            sources=tuple(s for b in boxes for s in b.sources),
        )


@dataclass(frozen=True)
class DetectionFrame:
    """One frame as a detector sees it. ``source`` names it in error messages."""

    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    boxes: np.ndarray | None = None  # (E, 4) float32 pixel xyxy, simulator instance boxes
    visible: np.ndarray | None = None  # (E,) bool, occlusion-tested
    entity_ids: tuple[int, ...] | None = None  # (E,)
    entity_names: tuple[str, ...] | None = None  # (E,)
    source: str = "frame"

    @classmethod
    def from_demonstration(cls, demo: Demonstration, t: int, *, with_rgb: bool = False) -> "DetectionFrame":
        if not 0 <= t < demo.num_frames:
            raise IndexError(f"episode {demo.episode.episode_id}: frame {t} outside 0..{demo.num_frames - 1}")
        return cls(
            rgb=demo.rgb[t] if with_rgb else None,
            boxes=demo.boxes[t],
            visible=demo.visible[t],
            entity_ids=tuple(int(i) for i in demo.entity_ids),
            entity_names=tuple(demo.entity_names),
            source=f"episode {demo.episode.episode_id} frame {t}",
        )

    @classmethod
    def from_observation(cls, obs: Observation, names_by_id: Mapping[int, str], source: str = "") -> "DetectionFrame":
        if not obs.has_instance_boxes:  # a real camera: image-only detectors (Grounding DINO) still work
            return cls(rgb=obs.rgb, boxes=np.zeros((0, 4), np.float32), visible=np.zeros(0, bool), entity_ids=(),
                       entity_names=(), source=source or f"observation step {obs.step}")
        ids = tuple(int(i) for i in obs.entity_ids)
        missing = [i for i in ids if i not in names_by_id]
        if missing:
            raise KeyError(f"{source or 'observation'}: entity ids {missing} have no name in names_by_id")
        return cls(
            rgb=obs.rgb,
            boxes=obs.boxes,
            visible=obs.visible,
            entity_ids=ids,
            entity_names=tuple(names_by_id[i] for i in ids),
            source=source or f"observation step {obs.step}",
        )

    @classmethod
    def from_image(cls, rgb: np.ndarray, source: str = "image") -> "DetectionFrame":
        return cls(rgb=rgb, source=source)


@runtime_checkable
class Detector(Protocol):
    name: str

    @property
    def identity(self) -> str:
        """Stable string for the prepared store's manifest."""

    def detect(self, frame: DetectionFrame, phrases: Sequence[str]) -> list[Box | None]: ...

    def detect_batch(self, frames: Sequence[DetectionFrame], phrases: Sequence[str]) -> list[list[Box | None]]: ...


# ---------------------------------------------------------------------------------------
# Simulator instance boxes (embedded benchmark)


def match_entities(phrase: str, entity_names: Sequence[str]) -> list[int]:
    """Indices of the scene entities a landmark phrase names.

    Rule: after ``normalize_phrase`` (lower case, no article, singular head noun), an entity
    whose name equals the phrase matches; if none does, every entity with the same head noun
    whose name contains all the phrase's modifiers matches ("box" -> "red box" and
    "blue box"; "wooden chair" -> nothing unless an entity is called that)."""
    target = normalize_phrase(phrase)
    names = [normalize_phrase(n) for n in entity_names]
    exact = [i for i, n in enumerate(names) if n == target]
    if exact or not target:
        return exact
    head = head_noun(target)
    modifiers = set(target.split()[:-1])
    return [i for i, n in enumerate(names) if head_noun(n) == head and modifiers <= set(n.split())]


class SimulatorDetector:
    """Boxes from the simulator's occlusion-tested instance boxes, matched by entity name.

    Several visible entities matching one phrase: ``multiple="union"`` (default, the paper's
    "all matched detections in a frame are included in the mask") returns their enclosing
    box; ``"largest"`` returns the one of largest area."""

    name = "simulator"

    def __init__(self, multiple: Literal["union", "largest"] = "union", min_area: float = 1.0) -> None:
        if multiple not in ("union", "largest"):
            raise ConfigError(f"detector.multiple={multiple!r} for the simulator detector: use 'union' or 'largest'")
        self.multiple = multiple
        self.min_area = min_area

    @classmethod
    def from_config(cls, cfg: "DetectorConfig") -> "SimulatorDetector":
        multiple = {None: "union", "best": "largest"}.get(cfg.multiple, cfg.multiple)
        return cls(multiple=multiple, min_area=cfg.min_area)

    @property
    def identity(self) -> str:
        return f"simulator-boxes-v1@{self.multiple}-min{self.min_area:g}"

    def detect(self, frame: DetectionFrame, phrases: Sequence[str]) -> list[Box | None]:
        if frame.boxes is None or frame.visible is None or frame.entity_names is None:
            raise ValueError(
                f"{frame.source}: the simulator detector needs instance boxes, visibility and entity names "
                "(build the frame with DetectionFrame.from_demonstration or from_observation)"
            )
        boxes = np.asarray(frame.boxes, dtype=np.float64)
        visible = np.asarray(frame.visible, dtype=bool)
        e = len(frame.entity_names)
        if boxes.shape != (e, 4) or visible.shape != (e,):
            raise ValueError(
                f"{frame.source}: boxes {boxes.shape} / visible {visible.shape} do not match {e} entity names"
            )
        ids = frame.entity_ids if frame.entity_ids is not None else tuple(range(e))
        out: list[Box | None] = []
        for phrase in phrases:
            found = [
                Box(*map(float, boxes[i]), score=1.0, sources=(int(ids[i]),))
                for i in match_entities(phrase, frame.entity_names)
                if visible[i]
            ]
            found = [b for b in found if b.area >= self.min_area]
            if not found:
                out.append(None)
            elif self.multiple == "union":
                out.append(Box.union(found))
            else:
                out.append(max(found, key=lambda b: b.area))
        return out

    def detect_batch(self, frames: Sequence[DetectionFrame], phrases: Sequence[str]) -> list[list[Box | None]]:
        return [self.detect(f, phrases) for f in frames]


# ---------------------------------------------------------------------------------------
# Grounding DINO through transformers (real data)


def build_caption(phrases: Sequence[str]) -> tuple[str, list[tuple[int, int]]]:
    """Grounding DINO's text prompt: lower-case phrases joined by ". " and ended with "."
    ("a red box. a plant."), with each phrase's character span in it."""
    caption, spans = "", []
    for p in phrases:
        p = " ".join(p.lower().strip().rstrip(".").split())
        if not p:
            raise ValueError(f"empty landmark phrase in {list(phrases)!r}")
        if caption:
            caption += " "
        spans.append((len(caption), len(caption) + len(p)))
        caption += p + "."
    return caption, spans


def phrase_token_spans(offsets: Sequence[tuple[int, int]], spans: Sequence[tuple[int, int]]) -> list[list[int]]:
    """Token positions inside each character span (special tokens have offset (0, 0))."""
    out = []
    for s, e in spans:
        out.append([i for i, (a, b) in enumerate(offsets) if b > a and a >= s and b <= e])
    return out


class GroundingDinoDetector:
    """Zero-shot boxes from a local Grounding DINO checkpoint through transformers.

    A query's box score is its largest token probability (what ``box_threshold`` is applied
    to, as in ``post_process_grounded_object_detection``); its score for phrase j is its
    largest probability over the tokens of phrase j. Each kept box goes to the phrase it
    scores highest, if that score passes ``text_threshold``. Per phrase, ``multiple="best"``
    (default) keeps the highest-scoring box, ``"union"`` the enclosing box of all of them.
    """

    name = "grounding_dino"

    def __init__(
        self,
        model_path: str | os.PathLike,
        *,
        box_threshold: float = 0.35,
        text_threshold: float = 0.25,
        multiple: Literal["best", "union"] = "best",
        device: str = "cpu",
        batch_size: int = 4,
    ) -> None:
        path = Path(model_path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"{path}: no Grounding DINO model here (no config.json); set detector.model_path to a local "
                "folder saved by save_pretrained (e.g. a copy of IDEA-Research/grounding-dino-tiny)"
            )
        if multiple not in ("best", "union"):
            raise ConfigError(f"detector.multiple={multiple!r} for grounding_dino: use 'best' or 'union'")
        import torch
        from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        self.processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
        self.model = AutoModelForZeroShotObjectDetection.from_pretrained(str(path), local_files_only=True)
        self.model.to(device).eval().requires_grad_(False)
        self.model_path = path
        self.box_threshold = box_threshold
        self.text_threshold = text_threshold
        self.multiple = multiple
        self.device = device
        self.batch_size = batch_size
        self._torch = torch
        digest = hashlib.sha256((path / "config.json").read_bytes()).hexdigest()[:10]
        self._identity = f"grounding-dino@{path.name}-{digest}-box{box_threshold:g}-text{text_threshold:g}-{multiple}"

    @classmethod
    def from_config(cls, cfg: "DetectorConfig") -> "GroundingDinoDetector":
        if cfg.model_path is None:
            raise ConfigError("detector.name=grounding_dino needs detector.model_path (a local model folder)")
        return cls(
            cfg.model_path,
            box_threshold=cfg.box_threshold,
            text_threshold=cfg.text_threshold,
            multiple={None: "best", "largest": "best"}.get(cfg.multiple, cfg.multiple),
            device=cfg.device,
            batch_size=cfg.batch_size,
        )

    @property
    def identity(self) -> str:
        return self._identity

    def detect(self, frame: DetectionFrame, phrases: Sequence[str]) -> list[Box | None]:
        return self.detect_batch([frame], phrases)[0]

    def _post_process(self, outputs, input_ids, sizes):
        post = self.processor.post_process_grounded_object_detection
        try:
            return post(outputs, input_ids, threshold=self.box_threshold, text_threshold=self.text_threshold,
                        target_sizes=sizes)  # fmt: skip
        except TypeError:  # transformers < 4.51 calls it box_threshold
            return post(outputs, input_ids, box_threshold=self.box_threshold, text_threshold=self.text_threshold,
                        target_sizes=sizes)  # fmt: skip

    def detect_batch(self, frames: Sequence[DetectionFrame], phrases: Sequence[str]) -> list[list[Box | None]]:
        torch = self._torch
        phrases = list(phrases)
        if not phrases:
            return [[] for _ in frames]
        unique = list(dict.fromkeys(" ".join(p.lower().split()) for p in phrases))
        caption, spans = build_caption(unique)
        enc = self.processor.tokenizer(caption, return_offsets_mapping=True)
        token_spans = phrase_token_spans(enc["offset_mapping"], spans)
        max_len = int(getattr(self.model.config, "max_text_len", 256))
        if len(enc["input_ids"]) > max_len:
            raise ValueError(f"caption {caption!r} has {len(enc['input_ids'])} tokens; Grounding DINO takes {max_len}")
        results: list[list[Box | None]] = []
        for start in range(0, len(frames), self.batch_size):
            chunk = frames[start : start + self.batch_size]
            images = []
            for f in chunk:
                if f.rgb is None or np.asarray(f.rgb).ndim != 3 or np.asarray(f.rgb).shape[-1] != 3:
                    raise ValueError(f"{f.source}: Grounding DINO needs an (H, W, 3) uint8 RGB image")
                images.append(np.asarray(f.rgb, dtype=np.uint8))
            inputs = self.processor(images=images, text=[caption] * len(images), return_tensors="pt")
            inputs = {k: v.to(self.device) for k, v in inputs.items()}
            with torch.no_grad():
                outputs = self.model(**inputs)
            sizes = [im.shape[:2] for im in images]
            processed = self._post_process(outputs, inputs["input_ids"], sizes)
            probs = outputs.logits.sigmoid().float().cpu()  # (B, Q, max_text_len)
            for b, res in enumerate(processed):
                keep = (probs[b].max(-1).values > self.box_threshold).nonzero().flatten()
                boxes = res["boxes"].float().cpu().numpy()
                if len(keep) != len(boxes):
                    raise RuntimeError("post_process_grounded_object_detection kept a different set of queries")
                # phrase score of each kept query: (K, J)
                per_phrase = torch.stack(
                    [probs[b][keep][:, toks].max(-1).values if toks else torch.zeros(len(keep)) for toks in token_spans],
                    -1,
                ) if len(keep) else torch.zeros(0, len(unique))  # fmt: skip
                found: dict[int, list[Box]] = {}
                for k in range(len(keep)):
                    j = int(per_phrase[k].argmax())
                    score = float(per_phrase[k, j])
                    if score > self.text_threshold:
                        x0, y0, x1, y1 = (float(v) for v in boxes[k])
                        found.setdefault(j, []).append(Box(x0, y0, x1, y1, score=score, sources=(int(keep[k]),)))
                by_phrase: dict[str, Box | None] = {}
                for j, p in enumerate(unique):
                    cands = found.get(j)
                    if not cands:
                        by_phrase[p] = None
                    elif self.multiple == "union":
                        by_phrase[p] = Box.union(cands)
                    else:
                        by_phrase[p] = max(cands, key=lambda c: c.score)
                results.append([by_phrase[" ".join(p.lower().split())] for p in phrases])
        return results


# ---------------------------------------------------------------------------------------
# The frozen vision tower's per-patch semantic classes (generated frames, embedded benchmark)


def category_of_phrase(phrase: str, class_names: Sequence[str]) -> int | None:
    """The semantic class a landmark phrase names, by head noun against each category's
    display name ("the red box" -> box, "office chair" -> office_chair); None if none does."""
    from finevln.datasets.scenes import CATEGORIES

    head = head_noun(phrase)
    for k, name in enumerate(class_names):
        display = CATEGORIES.get(name, {}).get("name", name.replace("_", " ")).replace("{color}", "").strip()
        if head and head == head_noun(display):
            return k
    return None


class TowerSemanticDetector:
    """Boxes from the frozen vision tower's per-patch semantic classes, which it was
    pretrained to predict (``finevln.encoders.vision.pretrain``): the landmark's box is the
    pixel extent of the largest 4-connected group of patches whose most likely class is the
    phrase's category, at least ``min_patches`` of them. For frames without simulator state,
    a learned world model's rollouts on the embedded benchmark. Colour and other modifiers
    are not told apart (a red box and a blue box are both "box"); Grounding DINO does that
    on real data."""

    name = "tower_semantic"

    def __init__(self, tower, class_names: Sequence[str], min_patches: int = 1, min_prob: float = 0.0) -> None:
        if len(class_names) > int(tower.semantic_head.out_features):
            raise ValueError(f"the vision tower predicts {tower.semantic_head.out_features} classes, fewer than the "
                             f"{len(class_names)} class names given")
        self.tower, self.class_names = tower, tuple(class_names)
        self.min_patches, self.min_prob = int(min_patches), float(min_prob)

    @property
    def identity(self) -> str:
        return f"tower-semantic-v1@{getattr(self.tower, 'identity', '?')}-min{self.min_patches}-p{self.min_prob:g}"

    def patch_classes(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(class (N, g, g) int, probability (N, g, g)) of uint8 frames (N, H, W, 3)."""
        import torch

        with torch.no_grad():
            feats = self.tower.encode(rgb)
            logits, _ = self.tower.heads(feats.to(next(self.tower.parameters()).device))
            prob, cls = logits.float().softmax(-1).max(-1)
        g = self.tower.grid_hw
        return cls.cpu().numpy().reshape(-1, *g), prob.cpu().numpy().reshape(-1, *g)

    def detect(self, frame: DetectionFrame, phrases: Sequence[str]) -> list[Box | None]:
        return self.detect_batch([frame], phrases)[0]

    def detect_batch(self, frames: Sequence[DetectionFrame], phrases: Sequence[str]) -> list[list[Box | None]]:
        if not frames:
            return []
        for f in frames:
            if f.rgb is None or np.asarray(f.rgb).ndim != 3 or np.asarray(f.rgb).shape[-1] != 3:
                raise ValueError(f"{f.source}: the tower-semantic detector needs an (H, W, 3) uint8 RGB image")
        rgb = np.stack([np.asarray(f.rgb, np.uint8) for f in frames])
        classes, probs = self.patch_classes(rgb)
        h, w = rgb.shape[1:3]
        gh, gw = classes.shape[1:]
        wanted = [category_of_phrase(p, self.class_names) for p in phrases]
        out = []
        for cls, prob in zip(classes, probs):
            row: list[Box | None] = []
            for k in wanted:
                hit = (cls == k) & (prob >= self.min_prob) if k is not None else np.zeros_like(cls, bool)
                comp = _largest_component(hit)
                if comp is None or len(comp) < self.min_patches:
                    row.append(None)
                    continue
                ys, xs = comp[:, 0], comp[:, 1]
                row.append(Box(xs.min() * w / gw, ys.min() * h / gh, (xs.max() + 1) * w / gw, (ys.max() + 1) * h / gh,
                               score=float(prob[ys, xs].mean()), sources=(int(k),)))
            out.append(row)
        return out


def _largest_component(mask: np.ndarray) -> np.ndarray | None:
    """Cells (n, 2) of the largest 4-connected True region of a small grid; None if empty."""
    seen = np.zeros_like(mask, bool)
    best = None
    for y0, x0 in zip(*np.nonzero(mask)):
        if seen[y0, x0]:
            continue
        stack, cells = [(y0, x0)], []
        seen[y0, x0] = True
        while stack:
            y, x = stack.pop()
            cells.append((y, x))
            for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                ny, nx = y + dy, x + dx
                if 0 <= ny < mask.shape[0] and 0 <= nx < mask.shape[1] and mask[ny, nx] and not seen[ny, nx]:
                    seen[ny, nx] = True
                    stack.append((ny, nx))
        if best is None or len(cells) > len(best):
            best = cells
    return None if best is None else np.asarray(best)


@dataclass(frozen=True)
class DetectorConfig:
    name: Annotated[str, OneOf(DETECTORS, "detectors")] = "simulator"
    # several boxes for one phrase: simulator union (default) | largest; grounding_dino best (default) | union
    multiple: Literal["union", "largest", "best"] | None = None
    min_area: float = 1.0  # simulator: boxes below this many square pixels count as not visible
    model_path: str | None = None  # grounding_dino: local folder (save_pretrained layout)
    box_threshold: Fraction = 0.35  # grounding_dino
    text_threshold: Fraction = 0.25  # grounding_dino
    device: str = "cpu"
    batch_size: PosInt = 4


# Name -> class: the one table of detectors.
DETECTORS: dict[str, type] = {"simulator": SimulatorDetector, "grounding_dino": GroundingDinoDetector}


def build_detector(cfg: DetectorConfig | None = None) -> Detector:
    cfg = cfg or DetectorConfig()
    if cfg.name not in DETECTORS:
        raise ConfigError(f"unknown detector {cfg.name!r}; known: {', '.join(sorted(DETECTORS))}")
    return DETECTORS[cfg.name].from_config(cfg)
