"""Recordings for rerun's viewer (``rerun-sdk``, the optional ``viz`` extra): the one place
that imports it, the recording stream written atomically to an ``.rrd`` file, the drawing
helpers the demonstration and rollout recordings share (first-person frames, boxes, patch
masks, attention heat maps, the top-down map) and ``summarize_recording``, which reads a file
back with rerun's own reader.

Conventions of every recording: one ``step`` timeline (the frame index of an episode); each
episode under ``episodes/<id>/``; images in pixels, the map in metres with x to the right and z
downwards (as ``finevln.envs.miniworld.topdown``, so a left turn turns counter-clockwise on
screen, as in the frames).
"""

from __future__ import annotations

import math
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from finevln.core.errors import FinevlnError

INSTALL = "pip install 'finevln[viz]'"
#: the colours of the paths on the map
PATH_COLOURS = {"reference": (120, 120, 120), "expert": (31, 119, 180), "policy": (214, 39, 40), "agent": (44, 160, 44)}
PATH_DRAW_ORDER = {"reference": 10.0, "expert": 11.0, "policy": 12.0}
MASK_COLOUR = (255, 200, 0, 110)  # B_{t+, j}: the patches a target is pooled over


class RerunMissing(FinevlnError):
    """``--rerun`` without rerun-sdk installed."""


def require_rerun(flag: str = "--rerun") -> Any:
    """The ``rerun`` module, or a one-line ``RerunMissing`` saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise RerunMissing(f"{flag} needs rerun-sdk, which is not installed: {INSTALL}") from None
    return rerun


def entity_part(text: str) -> str:
    """``text`` as one entity-path part (episode ids hold '-' and may hold '/')."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(text))


@contextmanager
def open_recording(path: str | Path, name: str, blueprint: Any = None) -> Iterator[Any]:
    """A ``rerun.RecordingStream`` saving to ``path`` (atomically: the file appears complete
    when the block ends without an error, else not at all) with ``blueprint`` as its layout."""
    from finevln.core.io import atomic_path

    rr = require_rerun()
    path = Path(path)
    if path.suffix != ".rrd":
        raise ValueError(f"{path}: a rerun recording is an .rrd file")
    with atomic_path(path) as tmp:
        rec = rr.RecordingStream(f"finevln-{name}")
        rec.save(str(tmp), default_blueprint=blueprint)
        try:
            yield rec
        finally:
            rec.flush()
            rec.disconnect()


def summarize_recording(path: str | Path) -> dict[str, dict[str, Any]]:
    """What an ``.rrd`` file holds, read back with rerun's own reader (``rerun.chunk.RrdReader``):
    {entity path: {"rows": rows logged, "steps": sorted ``step`` values (empty for static
    data), "static": True when only static data, "components": {component (e.g.
    ``Image:buffer``, ``Clear:is_recursive``): sorted steps it was logged at}}}."""
    require_rerun()
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, Any]] = {}
    for chunk in RrdReader(str(path)).stream().collect().stream():
        entity = chunk.entity_path
        if entity.startswith("/__"):  # the recording's own properties
            continue
        info = out.setdefault(entity, {"rows": 0, "steps": set(), "static": True, "components": {}})
        info["rows"] += chunk.num_rows
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else [None] * batch.num_rows
        info["static"] = info["static"] and chunk.is_static
        info["steps"] |= {int(v) for v in steps if v is not None}
        for name in batch.schema.names:
            if ":" in name:  # a component column: null where a row did not log it
                logged = batch.column(name).is_valid().to_pylist()
                info["components"].setdefault(name, set()).update(int(v) for v, ok in zip(steps, logged)
                                                                  if ok and v is not None)
    return {k: {**v, "steps": sorted(v["steps"]), "components": {c: sorted(s) for c, s in v["components"].items()}}
            for k, v in sorted(out.items())}


def recorded_texts(path: str | Path, entity: str) -> list[str]:
    """The ``TextDocument`` texts logged at ``entity`` (static or not), in the file's order."""
    require_rerun()
    from rerun.chunk import RrdReader

    texts: list[str] = []
    for chunk in RrdReader(str(path)).stream().collect().stream():
        if chunk.entity_path.strip("/") == entity.strip("/"):
            batch = chunk.to_record_batch()
            if "TextDocument:text" in batch.schema.names:
                texts += [t for row in batch.column("TextDocument:text").to_pylist() if row for t in row]
    return texts


def hex_rgb(colour: str) -> tuple[int, int, int]:
    c = colour.lstrip("#")
    return int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)


def _xz(points: Any) -> np.ndarray:
    """[[x, y, z], ...] or [[x, z], ...] -> (N, 2) map coordinates (x, z)."""
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    return p[:, [0, 2]] if p.shape[1] == 3 else p[:, :2]


# --------------------------------------------------------------------------- frames


def log_frame(rec: Any, path: str, rgb: np.ndarray, depth: np.ndarray | None = None) -> None:
    """``path/rgb`` (and ``path/depth`` in metres) of one step."""
    import rerun as rr

    rec.log(f"{path}/rgb", rr.Image(np.asarray(rgb, np.uint8)))
    if depth is not None:
        rec.log(f"{path}/depth", rr.DepthImage(np.asarray(depth, np.float32), meter=1.0))


def log_boxes(rec: Any, path: str, boxes: np.ndarray, labels: Sequence[str], colours: Sequence[Any]) -> None:
    """Pixel xyxy boxes with their labels (an empty set clears the previous step's)."""
    import rerun as rr

    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    rec.log(path, rr.Boxes2D(array=boxes, array_format=rr.Box2DFormat.XYXY, labels=list(labels),
                             colors=list(colours) or None, show_labels=True))


def log_mask_classes(rec: Any, path: str) -> None:
    """The classes of the patch masks under ``path`` (static): 0 outside (transparent), 1 in B."""
    import rerun as rr

    rec.log(path, rr.AnnotationContext([rr.AnnotationInfo(id=0, label="outside", color=(0, 0, 0, 0)),
                                        rr.AnnotationInfo(id=1, label="B (patches pooled)", color=MASK_COLOUR)]),
            static=True)


def patch_mask_image(mask: np.ndarray, grid_hw: Sequence[int], image_hw: Sequence[int]) -> np.ndarray:
    """A patch mask (Np,) on the f_enc grid as a (H, W) uint8 class image (1 = in the mask)."""
    gh, gw = int(grid_hw[0]), int(grid_hw[1])
    h, w = int(image_hw[0]), int(image_hw[1])
    grid = np.asarray(mask, bool).reshape(gh, gw).astype(np.uint8)
    rows = np.minimum(np.arange(h) * gh // h, gh - 1)
    cols = np.minimum(np.arange(w) * gw // w, gw - 1)
    return grid[rows][:, cols]


def log_masked_frame(rec: Any, path: str, rgb: np.ndarray, mask: np.ndarray | None, grid_hw: Sequence[int],
                     box: np.ndarray | None = None, label: str = "") -> None:
    """A frame at ``path`` with a patch mask over it (``path/mask``, B_{t+, j}) and its box."""
    import rerun as rr

    rgb = np.asarray(rgb, np.uint8)
    rec.log(path, rr.Image(rgb))
    if mask is not None:
        rec.log(f"{path}/mask", rr.SegmentationImage(patch_mask_image(mask, grid_hw, rgb.shape[:2]), opacity=0.6))
    else:
        clear(rec, f"{path}/mask")
    # a box of its own, or none (never the previous step's)
    log_boxes(rec, f"{path}/box", np.zeros((0, 4)) if box is None else box, [label] if box is not None else [],
              [MASK_COLOUR[:3]] if box is not None else [])



def heat_image(weights: np.ndarray, image_hw: Sequence[int]) -> np.ndarray:
    """Attention weights on a (gh, gw) grid as an RGBA (H, W, 4) overlay: red, its opacity the
    weight relative to the largest."""
    w = np.asarray(weights, np.float64)
    w = w / w.max() if w.max() > 0 else w
    gh, gw = w.shape
    h, width = int(image_hw[0]), int(image_hw[1])
    up = w[np.minimum(np.arange(h) * gh // h, gh - 1)][:, np.minimum(np.arange(width) * gw // width, gw - 1)]
    out = np.zeros((h, width, 4), np.uint8)
    out[..., 0] = 255
    out[..., 1] = (80 * (1 - up)).astype(np.uint8)
    out[..., 3] = (200 * up).astype(np.uint8)
    return out


# --------------------------------------------------------------------------- the map


def log_scene_map(rec: Any, path: str, scene: Any, landmark_ids: Sequence[int] = ()) -> None:
    """The house (static): rooms, walls with their doorways, entities (route landmarks
    numbered in route order, named)."""
    import rerun as rr

    from finevln.envs.miniworld.grid import wall_segments
    from finevln.envs.miniworld.topdown import entity_colour

    rooms = list(scene.rooms)
    rec.log(f"{path}/rooms", rr.Boxes2D(mins=[(r.min_x, r.min_z) for r in rooms],
                                        sizes=[(r.max_x - r.min_x, r.max_z - r.min_z) for r in rooms],
                                        labels=[f"room {r.room_id}" for r in rooms], colors=[(170, 170, 170)] * len(rooms),
                                        radii=0.01), static=True)
    walls = [[(x0, z0), (x1, z1)] for (x0, z0), (x1, z1) in wall_segments(scene)]
    rec.log(f"{path}/walls", rr.LineStrips2D(walls, colors=[(30, 30, 30)] * len(walls), radii=0.05), static=True)
    order = {int(e): k for k, e in enumerate(landmark_ids)}
    ents = list(scene.entities)
    labels = [f"{order[e.entity_id] + 1}. {e.name}" if e.entity_id in order else e.name for e in ents]
    rec.log(f"{path}/entities", rr.Points2D([(e.position[0], e.position[2]) for e in ents],
                                            radii=[max(e.radius, 0.12) for e in ents], labels=labels,
                                            colors=[hex_rgb(entity_colour(e.category, e.color)) for e in ents],
                                            show_labels=True), static=True)


def log_episode_map(rec: Any, path: str, episode: Any, scene: Any = None, success_distance: float | None = None,
                    expert_positions: np.ndarray | None = None) -> None:
    """Static parts of an episode's map: the house (when ``scene`` is known), the reference path,
    the expert's path, the start and the goal with its success circle."""
    import rerun as rr

    if scene is not None:
        log_scene_map(rec, f"{path}/house", scene, getattr(episode, "landmark_ids", ()))
    log_path(rec, f"{path}/reference_path", episode.reference_path, "reference", static=True)
    if expert_positions is not None:
        log_path(rec, f"{path}/expert_path", expert_positions, "expert", static=True)
    sx, sz = _xz([episode.start_position])[0]
    gx, gz = _xz([episode.goal_position])[0]
    rec.log(f"{path}/start", rr.Points2D([(sx, sz)], radii=0.15, colors=[PATH_COLOURS["agent"]], labels=["start"]),
            static=True)
    rec.log(f"{path}/goal", rr.Points2D([(gx, gz)], radii=0.18, colors=[(214, 39, 40)], labels=["goal"]), static=True)
    if success_distance:
        a = np.linspace(0, 2 * math.pi, 49)
        circle = np.stack([gx + success_distance * np.cos(a), gz + success_distance * np.sin(a)], 1)
        rec.log(f"{path}/goal/success_radius", rr.LineStrips2D([circle], colors=[(214, 39, 40)], radii=0.02),
                static=True)


def log_path(rec: Any, path: str, points: Any, kind: str, static: bool = False) -> None:
    import rerun as rr

    xz = _xz(points)
    rec.log(path, rr.LineStrips2D([xz], colors=[PATH_COLOURS[kind]], radii=0.06 if kind == "expert" else 0.04,
                                  labels=[kind.replace("_", " ")], draw_order=PATH_DRAW_ORDER.get(kind)), static=static)


def log_pose(rec: Any, path: str, position: Sequence[float], yaw: float, kind: str = "agent", label: str = "") -> None:
    """The agent at ``position`` facing ``yaw`` (a point and an arrow on the map)."""
    import rerun as rr

    x, z = _xz([position])[0]
    colour = PATH_COLOURS[kind]
    rec.log(path, rr.Points2D([(x, z)], radii=0.16, colors=[colour], labels=[label] if label else None, draw_order=20.0))
    rec.log(f"{path}/heading", rr.Arrows2D(origins=[(x, z)], vectors=[(0.6 * math.cos(yaw), -0.6 * math.sin(yaw))],
                                           colors=[colour], radii=0.05, draw_order=20.0))


def log_text(rec: Any, path: str, text: str, static: bool = False) -> None:
    import rerun as rr

    rec.log(path, rr.TextDocument(text, media_type="text/markdown"), static=static)


def clear(rec: Any, path: str) -> None:
    """Nothing at ``path`` (and below) from this step on: a target a step does not have."""
    import rerun as rr

    rec.log(path, rr.Clear(recursive=True))
