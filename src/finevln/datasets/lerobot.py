"""Trajectories in the LeRobot v2.1 layout of InternData-N1 (docs/formats.md), one folder per scene:

    <scene_dir>/meta/info.json              codebase_version v2.1, fps, features, path templates
    <scene_dir>/meta/episodes.jsonl         {"episode_index", "length", "tasks": [instruction]}
    <scene_dir>/meta/tasks.jsonl            {"task_index", "task"}
    <scene_dir>/data/chunk-000/episode_000000.parquet
    <scene_dir>/videos/chunk-000/observation.images.rgb.150cm_0deg/episode_000000_{t}.jpg
    <scene_dir>/videos/chunk-000/observation.images.depth.150cm_0deg/episode_000000_{t}.png

Parquet columns: ``action`` (Habitat ids), ``pose.150cm_0deg`` (16 floats, the row-major 4x4
camera-to-world, OpenCV camera axes), LeRobot's ``index`` / ``episode_index`` /
``frame_index`` / ``timestamp`` / ``task_index``, and the simulator's extras ``position``,
``yaw``, ``waypoint`` (x, z, yaw), ``distance_to_goal``, ``intrinsics`` (9 floats),
``entity_ids``, ``boxes`` (E x 4 pixel xyxy, flattened) and ``visible`` (E); a DAgger rollout
adds its own columns (``extra``, docs/dagger.md). Depth PNGs are uint16 millimetres. Every file
is written atomically.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from finevln.core.io import atomic_path, atomic_write_text

CHUNK_SIZE = 1000
CODEBASE_VERSION = "v2.1"
FPS = 1  # one frame per action


def camera_key(height_cm: int = 150, pitch_deg: int = 0) -> str:
    return f"{height_cm}cm_{pitch_deg}deg"


def chunk_of(episode_index: int) -> str:
    return f"chunk-{episode_index // CHUNK_SIZE:03d}"


def parquet_path(scene_dir: Path, episode_index: int) -> Path:
    return Path(scene_dir) / "data" / chunk_of(episode_index) / f"episode_{episode_index:06d}.parquet"


def frame_path(scene_dir: Path, episode_index: int, t: int, kind: str, cam: str, ext: str) -> Path:
    return (Path(scene_dir) / "videos" / chunk_of(episode_index) / f"observation.images.{kind}.{cam}"
            / f"episode_{episode_index:06d}_{t}.{ext}")


def encode_rgb(rgb: np.ndarray, fmt: str, quality: int = 95) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    if fmt == "jpg":
        Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    else:
        Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def encode_depth(depth_m: np.ndarray) -> bytes:
    """uint16 millimetres (clipped at 65.535 m) as a 16-bit PNG."""
    from PIL import Image

    mm = np.clip(np.round(np.asarray(depth_m, dtype=np.float64) * 1000.0), 0, 65535).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG")
    return buf.getvalue()


def write_frame_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary name, then rename: atomic against interruption. No fsync per
    frame (it tripled generation time); the episode's parquet and record, written after its
    frames, are fsynced."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:  # a full disk leaves no (zero-byte) temporary behind
        tmp.unlink(missing_ok=True)
        raise


def write_frames(scene_dir: Path, episode_index: int, rgb: Sequence[np.ndarray], depth: Sequence[np.ndarray] | None,
                 cam: str = camera_key(), rgb_format: str = "jpg", jpeg_quality: int = 95) -> None:
    for t, img in enumerate(rgb):
        write_frame_bytes(frame_path(scene_dir, episode_index, t, "rgb", cam, rgb_format), encode_rgb(img, rgb_format, jpeg_quality))
    for t, d in enumerate(depth or ()):
        write_frame_bytes(frame_path(scene_dir, episode_index, t, "depth", cam, "png"), encode_depth(d))


def write_parquet(scene_dir: Path, episode_index: int, columns: dict[str, Any], cam: str = camera_key(),
                  extra: dict[str, np.ndarray] | None = None) -> Path:
    """One episode's table; ``columns`` holds per-frame arrays (see the module docstring);
    ``extra``: more per-frame columns by name, (T+1,) a scalar each, (T+1, K) a list of K."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    actions = np.asarray(columns["action"], dtype=np.int64)
    n = len(actions)
    poses = np.asarray(columns["pose"], dtype=np.float64).reshape(n, 16)
    table: dict[str, Any] = {
        "index": pa.array(np.arange(n, dtype=np.int64)),
        "episode_index": pa.array(np.full(n, episode_index, dtype=np.int64)),
        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        "timestamp": pa.array((np.arange(n) / FPS).astype(np.float32)),
        "task_index": pa.array(np.full(n, int(columns.get("task_index", 0)), dtype=np.int64)),
        "action": pa.array(actions),
        f"pose.{cam}": pa.array(list(poses), type=pa.list_(pa.float64(), 16)),
    }
    fixed = {"position": 3, "waypoint": 3, "intrinsics": 9}
    for name, width in fixed.items():
        if name in columns:
            vals = np.asarray(columns[name], dtype=np.float64).reshape(n, width)
            table[name] = pa.array(list(vals), type=pa.list_(pa.float64(), width))
    for name in ("yaw", "distance_to_goal"):
        if name in columns:
            table[name] = pa.array(np.asarray(columns[name], dtype=np.float64))
    if "boxes" in columns:
        boxes = np.asarray(columns["boxes"], dtype=np.float32)
        ids = np.asarray(columns["entity_ids"], dtype=np.int64)
        vis = np.asarray(columns["visible"], dtype=bool)
        table["entity_ids"] = pa.array([ids] * n, type=pa.list_(pa.int64()))
        table["boxes"] = pa.array(list(boxes.reshape(n, -1)), type=pa.list_(pa.float32()))
        table["visible"] = pa.array(list(vis.reshape(n, -1)), type=pa.list_(pa.bool_()))
    for name, values in (extra or {}).items():
        values = np.asarray(values)
        if values.shape[0] != n or values.ndim > 2:
            raise ValueError(f"column {name}: expected ({n},) or ({n}, K) values, got shape {values.shape}")
        table[name] = pa.array(values) if values.ndim == 1 else \
            pa.array(list(values), type=pa.list_(pa.from_numpy_dtype(values.dtype), values.shape[1]))
    path = parquet_path(scene_dir, episode_index)
    with atomic_path(path) as tmp:
        pq.write_table(pa.table(table), tmp)
    return path


def write_scene_meta(scene_dir: Path, episodes: list[dict[str, Any]], features: dict[str, Any], cam: str = camera_key(),
                     extra: dict[str, Any] | None = None) -> None:
    """meta/episodes.jsonl, tasks.jsonl and info.json for one scene folder."""
    scene_dir = Path(scene_dir)
    episodes = sorted(episodes, key=lambda e: e["episode_index"])
    tasks: dict[str, int] = {}
    for e in episodes:
        for t in e["tasks"]:
            tasks.setdefault(t, len(tasks))
    atomic_write_text(scene_dir / "meta" / "episodes.jsonl", "".join(json.dumps(e) + "\n" for e in episodes))
    atomic_write_text(scene_dir / "meta" / "tasks.jsonl", "".join(json.dumps({"task_index": i, "task": t}) + "\n" for t, i in tasks.items()))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "fps": FPS,
        "chunks_size": CHUNK_SIZE,
        "total_episodes": len(episodes),
        "total_frames": int(sum(e["length"] for e in episodes)),
        "total_tasks": len(tasks),
        "total_chunks": (max((e["episode_index"] for e in episodes), default=0) // CHUNK_SIZE) + 1,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}_{frame_index}.{ext}",
        "camera": cam,
        "features": features,
    }
    info.update(extra or {})
    atomic_write_text(scene_dir / "meta" / "info.json", json.dumps(info, indent=2))


# --- reading --------------------------------------------------------------------------------

def read_jsonl(path: Path) -> list[dict[str, Any]]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: file does not exist")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{n}: not valid JSON ({e})") from e
    return rows


def read_parquet(path: Path, what: str = "") -> dict[str, np.ndarray]:
    """All columns as numpy arrays (list columns stacked); errors name the file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    label = f"{what}: " if what else ""
    if not path.exists():
        raise FileNotFoundError(f"{label}{path}: trajectory parquet does not exist")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise ValueError(f"{label}{path}: not a readable parquet file ({e})") from e
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table.column(name).to_pylist()
        try:
            out[name] = np.asarray(col)
        except ValueError:  # ragged lists
            out[name] = np.asarray(col, dtype=object)
    return out


def load_image(path: Path, what: str = "") -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    label = f"{what}: " if what else ""
    if not path.exists():
        raise FileNotFoundError(f"{label}{path}: frame image does not exist")
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im)
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise ValueError(f"{label}{path}: not a readable image ({e})") from e


def load_rgb_frames(paths: Sequence[Path], what: str = "") -> np.ndarray:
    frames = []
    for p in paths:
        img = load_image(p, what)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        frames.append(img[..., :3].astype(np.uint8))
    return np.stack(frames)


def load_depth_frames(paths: Sequence[Path], what: str = "", max_depth: float | None = None) -> np.ndarray:
    """Metres from uint16 millimetre PNGs (``max_depth`` clips, e.g. InternNav's 5 m)."""
    frames = []
    for p in paths:
        mm = load_image(p, what)
        if mm.ndim != 2:
            raise ValueError(f"{what}: {p}: depth PNG must be single-channel, got shape {mm.shape}")
        d = mm.astype(np.float32) / 1000.0
        frames.append(np.minimum(d, max_depth) if max_depth is not None else d)
    return np.stack(frames)
