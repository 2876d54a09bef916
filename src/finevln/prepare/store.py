"""The prepared store: what ``finevln prepare`` writes and training reads.

Layout, one directory per split::

    <store>/<split>/store_config.json      written first: config, its hash, identities, episode list
    <store>/<split>/chunks/<episode>.safetensors   one chunk per finished episode (atomic)
    <store>/<split>/chunks/<episode>.skip.json     an episode that could not be prepared, and why
    <store>/<split>/written/<episode>.json         the size and SHA-256 a chunk was written with
    <store>/<split>/manifest.json          written once every episode is done: counts, skip
                                           reasons, and the size and SHA-256 of every chunk

A chunk is the unit of work: it is written atomically when its episode is finished, so an
interrupted run keeps every finished episode and a rerun continues with the others. Its
contents are a deterministic function of the inputs and the config, so the resumed store is
byte-identical to an uninterrupted one; the manifest holds no timestamps for the same reason.

Integrity: a chunk's size and SHA-256 are recorded from the bytes its writer encoded, and the
manifest takes them from those records, never from the file on disk. ``prepare`` rebuilds an
existing chunk that differs from its record (or has none) instead of listing it, and training
verifies every chunk it reads against the manifest (hashed once per process).
Arrays are stored with ``safetensors`` (teacher features float16); ``CHUNK_ARRAYS`` lists
them with their shapes.
"""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from finevln.core.io import atomic_write_bytes, atomic_write_json, file_mismatch, read_json, sha256_once

FORMAT = "finevln-prepared-store"
FORMAT_VERSION = 1

# name -> (dtype, shape in terms of T1 = T + 1 frames, S = max_slots, Np, Ds, Dg, Dt, K, Li, S)
CHUNK_ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "semantic": ("float16", ("T1", "Np", "Ds")),  # f_enc(o_u) of every frame: policy input + s targets
    "geometric": ("float16", ("T1", "Np", "Dg")),  # f_geo(o_u) of every frame: g targets
    "actions": ("int64", ("T1",)),
    "positions": ("float64", ("T1", "3")),
    "yaws": ("float64", ("T1",)),
    "instruction_ids": ("int32", ("Li",)),
    "landmark_text": ("float32", ("S", "Dt")),  # c_j, zeros for empty slots
    "landmark_valid": ("bool", ("S",)),  # mu_j
    "reach_frame": ("int32", ("S",)),  # r_j, -1 for empty slots
    "future_frame": ("int32", ("T1", "S")),  # t+_j, -1 = none
    "future_patch_mask": ("bool", ("T1", "S", "Np")),
    "future_box": ("float32", ("T1", "S", "4")),
    "current_box": ("float32", ("T1", "S", "4")),
    "current_box_valid": ("bool", ("T1", "S")),
    "implicit_slot": ("int32", ("T1",)),  # j(i)
    "positive_frame": ("int32", ("T1",)),
    "positive_patch_mask": ("bool", ("T1", "Np")),
    "positive": ("float16", ("T1", "Ds")),  # y = Pool(f_enc(o_t+) | B_{t+, j(i)})
    "counterfactual": ("float16", ("T1", "K", "Ds")),
    "counterfactual_valid": ("bool", ("T1", "K")),
    "counterfactual_step": ("int32", ("T1", "K")),  # t~ of each negative, -1 = none
}


# Arrays only a DAgger rollout's chunk holds: the expert's labels from each visited frame where
# they are not the next frames of the chunk itself (L = the rollout's look-ahead, C its waypoints).
OPTIONAL_CHUNK_ARRAYS: dict[str, tuple[str, tuple[str, ...]]] = {
    "action_chunk": ("int64", ("T1", "L")),  # the expert's next L actions from frame t, -100 past its STOP
    "trajectory": ("float32", ("T1", "C", "3")),  # its waypoints (dx, dy, dyaw) from frame t
    "trajectory_mask": ("bool", ("T1", "C")),
}

META_KEY = "finevln"


class StoreError(ValueError):
    """A prepared store that cannot be used as it is; the message names the file."""


def code_version() -> str:
    """finevln version plus the git SHA of the checkout (with ``-dirty``), when there is one."""
    from finevln.core.version import __version__

    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{__version__}+{sha[:12]}" if sha else __version__


def chunk_stem(episode_id: str) -> str:
    """A file name for an episode id; ids with other characters get a hash suffix."""
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", str(episode_id))
    if safe != str(episode_id) or not safe or safe.startswith("."):
        safe = f"{safe.lstrip('.')}-{hashlib.sha1(str(episode_id).encode()).hexdigest()[:10]}"
    return safe


def encode_chunk(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> bytes:
    from safetensors.numpy import save

    missing = sorted(set(CHUNK_ARRAYS) - set(arrays))
    if missing:
        raise ValueError(f"chunk is missing arrays: {', '.join(missing)}")
    out = {}
    for name, (dtype, _) in CHUNK_ARRAYS.items():
        out[name] = np.ascontiguousarray(arrays[name], dtype=np.dtype(dtype))
    for name, (dtype, _) in OPTIONAL_CHUNK_ARRAYS.items():
        if arrays.get(name) is not None:
            out[name] = np.ascontiguousarray(arrays[name], dtype=np.dtype(dtype))
    # One metadata key: safetensors keeps metadata in a hash map whose order varies between
    # calls, so several keys would make the bytes (and the SHA-256) non-deterministic.
    return save(out, metadata={META_KEY: json.dumps(meta, sort_keys=True)})


def _meta(f: Any, path: Path) -> dict[str, Any]:
    raw = (f.metadata() or {}).get(META_KEY)
    if raw is None:
        raise StoreError(f"{path}: no finevln metadata in the chunk header")
    return json.loads(raw)


def read_chunk(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="np") as f:
            meta = _meta(f, path)
            arrays = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # safetensors raises several types for a bad file
        raise StoreError(f"{path}: not a readable chunk ({type(e).__name__}: {e})") from e
    return arrays, meta


class SplitStore:
    """One split of a store on disk: writes chunks during preparation, reads them after."""

    def __init__(self, root: str | Path, split: str) -> None:
        self.root = Path(root)
        self.split = split
        self.dir = self.root / split
        self.chunks = self.dir / "chunks"

    # -- paths -------------------------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.dir / "store_config.json"

    @property
    def manifest_path(self) -> Path:
        return self.dir / "manifest.json"

    def chunk_path(self, episode_id: str) -> Path:
        return self.chunks / f"{chunk_stem(episode_id)}.safetensors"

    def skip_path(self, episode_id: str) -> Path:
        return self.chunks / f"{chunk_stem(episode_id)}.skip.json"

    def record_path(self, episode_id: str) -> Path:
        return self.dir / "written" / f"{chunk_stem(episode_id)}.json"

    # -- preparation ---------------------------------------------------------------------
    def begin(self, record: dict[str, Any]) -> dict[str, Any]:
        """Start or resume: write ``store_config.json``, or check that the existing one was
        made with the same config hash and episode list (else resuming would mix stores). An
        episode list that extends the store's (the same episodes first, in the same order: a
        data root whose val_seen grew, ``finevln generate``'s GROWABLE counts) grows the store:
        its finished episodes are kept and the new ones prepared."""
        if self.config_path.exists():
            old = read_json(self.config_path)
            was, now = list(old.get("episodes") or []), list(record.get("episodes") or [])
            if old.get("config_hash") == record.get("config_hash") and len(now) > len(was) and now[:len(was)] == was:
                print(f"{self.dir}: the split grew ({len(was)} -> {len(now)} episodes); the {len(was)} prepared "
                      "ones are kept", flush=True)
                old = {**old, "episodes": now}
                atomic_write_json(self.config_path, old)
                return old
            for key in ("config_hash", "episodes"):
                if old.get(key) != record.get(key):
                    what = "config" if key == "config_hash" else "episode list"
                    raise StoreError(
                        f"{self.config_path}: this store was started with a different {what} "
                        f"({key} {str(old.get(key))[:60]!r} vs now {str(record.get(key))[:60]!r}); "
                        "prepare into a new --out directory or delete the old one"
                    )
            return old
        self.chunks.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.config_path, record)
        return record

    def is_done(self, episode_id: str) -> bool:
        return self.chunk_path(episode_id).exists() or self.skip_path(episode_id).exists()

    def write_episode(self, episode_id: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> int:
        data = encode_chunk(arrays, {"episode_id": episode_id, **meta})
        # The record first: another shard may finalize the split the moment the chunk appears
        # (``is_done`` looks for the chunk), and must find its record then. A crash between
        # the two leaves a record without a chunk: the episode is not done and is redone.
        atomic_write_json(self.record_path(episode_id), {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()})
        atomic_write_bytes(self.chunk_path(episode_id), data)
        return len(data)

    def written(self, episode_id: str, listed: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
        """The size and SHA-256 the chunk of ``episode_id`` was written with: its record, else
        (a store from before records) its entry in the manifest, given as ``listed``; None if
        neither exists."""
        path = self.record_path(episode_id)
        return read_json(path) if path.is_file() else listed.get(episode_id)

    def listed(self) -> dict[str, dict[str, Any]]:
        """The manifest's entries by episode id; empty without a readable manifest."""
        try:
            return {e["episode_id"]: e for e in read_json(self.manifest_path).get("episodes", [])}
        except (FileNotFoundError, ValueError, AttributeError, KeyError, TypeError):
            return {}

    def untrusted_chunks(self, episode_ids: list[str]) -> dict[str, str]:
        """The existing chunks among ``episode_ids`` that differ from the size and SHA-256 they
        were written with, or have no such record, each with what is wrong. A chunk of a store
        from before records that matches its manifest entry gets its record from that entry."""
        listed = self.listed()
        out = {}
        for episode_id in episode_ids:
            path = self.chunk_path(episode_id)
            if not path.exists():
                continue
            want = self.written(episode_id, listed)
            if want is None:
                out[episode_id] = "no record of the size and SHA-256 it was written with"
            elif problem := file_mismatch(path, want, "its write record"):
                out[episode_id] = problem
            elif not self.record_path(episode_id).exists():
                atomic_write_json(self.record_path(episode_id), {"bytes": int(want["bytes"]), "sha256": want["sha256"]})
        return out

    def discard(self, episode_id: str) -> None:
        """Remove a chunk to rebuild it, and the manifest that may list it (rewritten when the
        split is complete again)."""
        self.chunk_path(episode_id).unlink(missing_ok=True)
        self.record_path(episode_id).unlink(missing_ok=True)
        self.manifest_path.unlink(missing_ok=True)

    def write_skip(self, episode_id: str, reason: str, detail: str) -> None:
        atomic_write_json(self.skip_path(episode_id), {"episode_id": episode_id, "reason": reason, "detail": detail})

    def finalize(self) -> dict[str, Any] | None:
        """Write ``manifest.json`` once every episode of ``store_config.json`` is done (by
        any shard: the content is the same whichever shard writes it). None if not yet."""
        record = read_json(self.config_path)
        episodes = record["episodes"]
        if not all(self.is_done(e) for e in episodes):
            return None
        from finevln.prepare.targets import TargetStats

        listed, skipped = [], []
        stats = TargetStats(max_slots=int(record["dims"]["max_slots"]))
        cf: dict[str, int] = {}
        skip_reasons: dict[str, int] = {}
        episode_counts: dict[str, int] = {}
        frames = 0
        before = self.listed()
        for episode_id in episodes:
            path = self.chunk_path(episode_id)
            if not path.exists():
                info = read_json(self.skip_path(episode_id))
                skipped.append(info)
                skip_reasons[info["reason"]] = skip_reasons.get(info["reason"], 0) + 1
                continue
            _, meta = read_chunk_meta(path)
            stats.add(TargetStats.from_dict(meta["target_stats"]))
            for k, v in meta["counterfactual_counts"].items():
                cf[k] = cf.get(k, 0) + int(v)
            for k, v in meta.get("episode_counts", {}).items():
                episode_counts[k] = episode_counts.get(k, 0) + int(v)
            frames += int(meta["num_frames"])
            written = self.written(episode_id, before)  # never the file's own hash: that would bless any change
            if written is None:
                raise StoreError(f"{path}: no record of the size and SHA-256 it was written with; rerun finevln "
                                 "prepare to rebuild it")
            listed.append({"episode_id": episode_id, "chunk": f"chunks/{path.name}", "num_frames": int(meta["num_frames"]),
                           "bytes": int(written["bytes"]), "sha256": written["sha256"]})
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "split": self.split,
            **{k: record[k] for k in ("config_hash", "config", "code_version", "identities", "dims", "data_root")},
            "counts": {
                "episodes_total": len(episodes),
                "episodes_kept": len(listed),
                "episodes_skipped": skip_reasons,
                "episode_flags": episode_counts,
                "frames": frames,
                "steps": stats.steps,
                "store_bytes": sum(e["bytes"] for e in listed),
                "targets": stats.to_dict(),
                "counterfactual": cf,
                "negative_similarity": negative_similarity([self.dir / e["chunk"] for e in listed]),
            },
            "episodes": listed,
            "skipped_episodes": skipped,
        }
        atomic_write_json(self.manifest_path, manifest)
        return manifest

    # -- reading -------------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        if not self.manifest_path.exists():
            hint = ("preparation is not finished (store_config.json exists): rerun finevln prepare to complete it"
                    if self.config_path.exists() else "no prepared split here: run finevln prepare first")
            raise StoreError(f"{self.manifest_path}: missing; {hint}")
        manifest = read_json(self.manifest_path)
        if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
            raise StoreError(f"{self.manifest_path}: not a {FORMAT} v{FORMAT_VERSION} manifest")
        return manifest

    def verified_chunk(self, entry: dict[str, Any], manifest: dict[str, Any]) -> Path:
        """The path of a chunk the manifest lists, after checking its size and SHA-256 against
        the manifest (hashed once per process); ``StoreError`` naming the chunk otherwise."""
        path = self.dir / entry["chunk"]
        problem = file_mismatch(path, entry, self.manifest_path.name)
        if problem:
            raise StoreError(f"{path}: {problem}; rerun finevln prepare --data {manifest.get('data_root') or 'DATA'} "
                             f"--out {self.root} --split {self.split} to rebuild it")
        return path


def _cosine_summary(values: list[np.ndarray]) -> dict[str, float | int]:
    v = np.concatenate(values) if values else np.zeros(0)
    if not len(v):
        return {"n": 0}
    q = np.quantile(v, [0.1, 0.5, 0.9])
    return {"n": int(len(v)), "mean": round(float(v.mean()), 4), "p10": round(float(q[0]), 4),
            "p50": round(float(q[1]), 4), "p90": round(float(q[2]), 4)}


def negative_similarity(chunks: list[Path]) -> dict[str, dict[str, float | int]]:
    """How hard L_imp's negatives are: the cosine of each anchor's positive y to its
    counterfactual negatives (same scene, post-divergence) and to the positives of another
    episode (the next one in the split, a cross-episode negative), in f_enc space standardised
    per channel over the split's positives (as FINE standardises targets). Near 1 = hard."""
    from safetensors import safe_open

    positives, cfs = [], []
    for path in chunks:
        with safe_open(str(path), framework="np") as f:
            ok = f.get_tensor("positive_frame") >= 0
            cf_ok = f.get_tensor("counterfactual_valid") & ok[:, None]
            positive = f.get_tensor("positive").astype(np.float64)  # read once, used for both kinds
            positives.append(positive[ok])
            cfs.append((positive, f.get_tensor("counterfactual").astype(np.float64), cf_ok))
    every = np.concatenate(positives) if positives else np.zeros((0, 1))
    if len(every) < 2:
        return {"counterfactual": {"n": 0}, "cross_episode": {"n": 0}}
    mean, std = every.mean(0), every.std(0) + 1e-6
    unit = lambda x: ((x - mean) / std) / np.maximum(np.linalg.norm((x - mean) / std, axis=-1, keepdims=True), 1e-12)  # noqa: E731
    cf_cos = [np.einsum("td,tkd->tk", unit(pos), unit(cf))[ok] for pos, cf, ok in cfs]
    cross = []
    for i, pos in enumerate(positives):
        other = positives[(i + 1) % len(positives)]
        if len(pos) and len(other) and len(positives) > 1:
            cross.append((unit(pos) @ unit(other).T).ravel())
    return {"counterfactual": _cosine_summary(cf_cos), "cross_episode": _cosine_summary(cross)}


def read_chunk_meta(path: Path) -> tuple[list[str], dict[str, Any]]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="np") as f:
            return list(f.keys()), _meta(f, path)
    except Exception as e:
        raise StoreError(f"{path}: not a readable chunk ({type(e).__name__}: {e})") from e


def _expected_shape(spec: tuple[str, ...], sizes: dict[str, int]) -> tuple[int, ...]:
    return tuple(int(s) if s.isdigit() else sizes[s] for s in spec)


def check_split(root: str | Path, split: str, *, deep: bool = True) -> list[str]:
    """Every problem found in one split: missing or resized chunks, SHA-256 mismatches,
    unreadable files, arrays of the wrong shape or dtype, counts that do not add up."""
    store = SplitStore(root, split)
    try:
        manifest = store.manifest()
    except (StoreError, ValueError, FileNotFoundError) as e:
        return [str(e)]
    problems: list[str] = []
    dims = manifest["dims"]
    frames = 0
    for entry in manifest["episodes"]:
        frames += int(entry["num_frames"])
        path = store.dir / entry["chunk"]
        if not path.exists():
            problems.append(f"{path}: chunk listed in the manifest is missing")
            continue
        if path.stat().st_size != entry["bytes"]:
            problems.append(f"{path}: size {path.stat().st_size} != {entry['bytes']} in the manifest")
            continue
        if deep and sha256_once(path) != entry["sha256"]:
            problems.append(f"{path}: SHA-256 differs from the manifest (corrupted or modified)")
            continue
        try:
            arrays, meta = read_chunk(path) if deep else ({}, read_chunk_meta(path)[1])
        except StoreError as e:
            problems.append(str(e))
            continue
        if meta.get("episode_id") != entry["episode_id"] or meta.get("config_hash") != manifest["config_hash"]:
            problems.append(f"{path}: episode id or config hash in the chunk differ from the manifest")
        t1 = int(meta.get("num_frames", -1))
        if t1 != entry["num_frames"]:
            problems.append(f"{path}: {t1} frames, manifest says {entry['num_frames']}")
        sizes = {"T1": t1, "S": dims["max_slots"], "Np": dims["num_patches"], "Ds": dims["semantic_dim"],
                 "Dg": dims["geometric_dim"], "Dt": dims["text_dim"], "K": dims["max_negatives"]}
        optional = {k: v for k, v in OPTIONAL_CHUNK_ARRAYS.items() if k in arrays}
        for name, (dtype, spec) in {**CHUNK_ARRAYS, **optional}.items() if deep else ():
            if name not in arrays:
                problems.append(f"{path}: array {name!r} missing")
                continue
            a = arrays[name]
            sizes_here = dict(sizes, Li=a.shape[0] if name == "instruction_ids" else 0,
                              L=a.shape[-1] if name == "action_chunk" else 0, C=a.shape[1] if a.ndim > 1 else 0)
            if str(a.dtype) != dtype or a.shape != _expected_shape(spec, sizes_here):
                problems.append(f"{path}: {name} is {a.dtype}{list(a.shape)}, expected {dtype}{list(_expected_shape(spec, sizes_here))}")
        if deep and "future_frame" in arrays:
            ff = arrays["future_frame"]
            if ff.size and (ff.max() >= t1 or ff.min() < -1):
                problems.append(f"{path}: future_frame indexes outside the episode's {t1} frames")
    counts = manifest["counts"]
    if frames != counts["frames"]:
        problems.append(f"{store.manifest_path}: counts.frames = {counts['frames']} but its episodes hold {frames}")
    if counts["steps"] != counts["frames"]:
        problems.append(f"{store.manifest_path}: counts.steps {counts['steps']} != counts.frames {counts['frames']}")
    n_skip = sum(counts["episodes_skipped"].values())
    if counts["episodes_kept"] != len(manifest["episodes"]) or counts["episodes_kept"] + n_skip != counts["episodes_total"]:
        problems.append(f"{store.manifest_path}: episode counts do not add up (kept + skipped != total)")
    for slot, d in enumerate(counts["targets"]["per_slot"]):
        if sum(d.values()) != counts["steps"]:
            problems.append(f"{store.manifest_path}: slot {slot} outcomes sum to {sum(d.values())}, not {counts['steps']} steps")
            break
    return problems


def check_store(root: str | Path, splits: list[str] | None = None, *, deep: bool = True) -> dict[str, list[str]]:
    """``check_split`` for the given splits, or every split directory under ``root`` (a
    directory holding ``manifest.json`` or ``store_config.json`` itself counts as one split)."""
    root = Path(root)
    if splits is None:
        if (root / "manifest.json").exists() or (root / "store_config.json").exists():
            return {root.name: check_split(root.parent, root.name, deep=deep)}
        splits = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        if not splits:
            return {str(root): [f"{root}: no prepared split found (expected <store>/<split>/manifest.json)"]}
    return {s: check_split(root, s, deep=deep) for s in splits}
