"""Training reads the prepared store: a torch ``Dataset`` of per-step samples and ``collate``
into the typed ``NavBatch`` (with ``FineTargets``). The vision tower never runs here: the
store holds f_enc of every frame, which is both the policy input (history, current) and the
semantic target.

* ``num_slots`` = the run's S (<= the store's ``max_slots``): the first S slots in mention
  order are kept, so S = 2/10/18 reuse one store. ``j(i)`` and the positive do not depend
  on S (the implicit token is not a slot).
* ``episode_ids``: a demonstration budget (nested subsets); unknown ids are an error.
* ``history`` frames: the ``history`` frames before t (``history_mode="recent"``) or spread
  evenly over 0..t-1 (``"uniform"``, NaVILA-style), left-padded with zeros, mask False.
* ``chunk`` = C: ``action_chunk`` holds a_t..a_{t+C-1} (-100 past the STOP at T);
  ``trajectory`` holds (dx, dy, dyaw) of frames t+1..t+C in the agent frame at t (x forward,
  y left, yaw counter-clockwise, wrapped to (-pi, pi]); zeros past T with ``trajectory_mask``
  False.
* ``shuffled_future=True``: the placebo: every episode's FINE targets are drawn from another
  episode (a seeded derangement over the dataset's episodes) at the same relative progress
  ``t' = round(t * T' / T)``; ``FineTargets.episode_index`` is then the donor's, so that an
  anchor's positive never reappears among its own negatives.
* Samples are flat dicts keyed by ``NavBatch`` field names, FINE targets under
  ``fine.<field>`` (``finevln.train.sources.base.Sample``); ``data_dims`` gives the trainer's ``DataDims`` and
  ``action_counts()`` the expert-action histogram (``finevln.train.sources.demos.StoreDataset``).
* Every chunk is checked against the manifest's size and SHA-256 when the dataset is built
  and again (a ``stat``, unless the file changed) when it is opened; a mismatch is a
  ``StoreError`` naming the chunk.
* ``targets="frames"``: for the ``OnlineTargetProvider``: samples carry their future frames
  (pixels from the demonstrations) instead of cached target features; use
  ``collate_with_frames`` to get ``(NavBatch, FutureFrames)``.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from finevln.core.batch import FineTargets, NavBatch
from finevln.core.motion import relative_waypoints
from finevln.prepare.store import OPTIONAL_CHUNK_ARRAYS, SplitStore, StoreError
from finevln.prepare.teachers import FutureFrames

IGNORE_INDEX = -100
_SMALL = ("actions", "positions", "yaws", "instruction_ids", "landmark_text", "landmark_valid", "future_frame",
          "future_patch_mask", "future_box", "current_box", "current_box_valid", "positive_frame",
          "positive_patch_mask", "positive", "counterfactual", "counterfactual_valid")


def derangement(n: int, seed: int) -> np.ndarray:
    """A seeded permutation with no fixed point (a random cycle): donor[i] != i."""
    if n < 2:
        raise ValueError("the shuffled-future placebo needs at least 2 episodes")
    order = np.random.default_rng(seed).permutation(n)
    donor = np.empty(n, np.int64)
    donor[order] = np.roll(order, -1)
    return donor


class PreparedDataset(Dataset):
    """Per-step samples of one split of a prepared store."""

    def __init__(
        self,
        store_dir: str | Path,
        split: str,
        num_slots: int,
        history: int = 8,
        chunk: int = 8,
        episode_ids: Sequence[str] | None = None,
        shuffled_future: bool = False,
        with_fine: bool = True,
        *,
        history_mode: str = "recent",
        seed: int = 0,
        targets: str = "cached",
        demonstrations: Callable[[str], Any] | None = None,
        cache_episodes: int = 64,
        global_index: dict[str, int] | None = None,
    ) -> None:
        """``global_index``: episode id -> the ``episode_index`` its samples carry (default: its
        place in this store's manifest); a DAgger round's rollouts take their demonstrations'."""
        self.store = SplitStore(store_dir, split)
        self.manifest = self.store.manifest()
        dims = self.manifest["dims"]
        if not 1 <= num_slots <= dims["max_slots"]:
            raise ValueError(f"num_slots={num_slots}: the store {self.store.dir} holds 1..{dims['max_slots']} slots")
        if history < 0 or chunk < 1:
            raise ValueError(f"history must be >= 0 and chunk >= 1, got {history}, {chunk}")
        if history_mode not in ("recent", "uniform"):
            raise ValueError(f"history_mode={history_mode!r} is unknown; known: recent, uniform")
        if targets not in ("cached", "frames"):
            raise ValueError(f"targets={targets!r} is unknown; known: cached, frames")
        self.num_slots, self.history, self.chunk = num_slots, history, chunk
        self.with_fine, self.history_mode, self.targets = with_fine, history_mode, targets
        self.dims = dims
        entries = self.manifest["episodes"]
        self.global_index = {e["episode_id"]: i for i, e in enumerate(entries)}  # stable m(i)
        if global_index is not None:
            self.global_index = {e: global_index[e] for e in self.global_index if e in global_index}
        if episode_ids is not None:
            unknown = [e for e in episode_ids if e not in self.global_index]
            if unknown:
                raise KeyError(f"{self.store.manifest_path}: {len(unknown)} episode ids of the subset are not in the "
                               f"store (first: {unknown[:5]}); skipped episodes: "
                               f"{[s['episode_id'] for s in self.manifest['skipped_episodes']][:5]}")
            wanted = set(episode_ids)
            entries = [e for e in entries if e["episode_id"] in wanted]
        if not entries:
            raise ValueError(f"{self.store.dir}: no episodes to train on")
        for entry in entries:  # every chunk read is the one the manifest lists (hashed once per process)
            self.store.verified_chunk(entry, self.manifest)
        self.entries = entries
        lengths = np.array([e["num_frames"] for e in entries])
        self._ep = np.repeat(np.arange(len(entries)), lengths)
        self._t = np.concatenate([np.arange(n) for n in lengths])
        self.donor = derangement(len(entries), seed) if shuffled_future else None
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = max(1, cache_episodes)
        self._handles: dict[tuple[int, int], Any] = {}
        self._demos = demonstrations
        if targets == "frames" and demonstrations is None:
            from finevln.datasets.reader import open_dataset  # the demonstrations the store was made from

            ds = open_dataset(self.manifest["data_root"], split)
            self._demos = ds.demonstration

    def __len__(self) -> int:
        return len(self._ep)

    def steps_to_go(self, index: int) -> int:
        """Frames between sample ``index`` and its episode's last frame (0 at the last)."""
        return int(self.entries[int(self._ep[index])]["num_frames"]) - 1 - int(self._t[index])

    @property
    def episode_ids(self) -> list[str]:
        return [e["episode_id"] for e in self.entries]

    @property
    def data_dims(self):
        """The trainer's ``DataDims`` (``self.dims`` is the store's raw ``dims`` dict)."""
        from finevln.core.batch import DataDims

        d = self.dims
        return DataDims(feature_dim=d["semantic_dim"], grid_hw=tuple(d["grid_hw"]), text_dim=d["text_dim"],
                        semantic_dim=d["semantic_dim"], geometric_dim=d["geometric_dim"], num_slots=self.num_slots,
                        history_frames=self.history, chunk=self.chunk,
                        has_fine_targets=self.with_fine and self.targets == "cached")

    def action_counts(self) -> torch.Tensor:
        """(NUM_ACTIONS,) counts of a_t over all samples (for the STOP-imbalance remedy)."""
        from finevln.core.actions import NUM_ACTIONS

        counts = torch.zeros(NUM_ACTIONS, dtype=torch.long)
        for ep in range(len(self.entries)):
            a = torch.as_tensor(self._small(ep)["actions"].astype(np.int64))
            counts += torch.bincount(a, minlength=NUM_ACTIONS)[:NUM_ACTIONS]
        return counts

    # -- storage -------------------------------------------------------------------------
    def _handle(self, ep: int):
        from safetensors import safe_open

        key = (os.getpid(), ep)  # mmap handles are per process (DataLoader workers fork)
        if key not in self._handles:
            if len(self._handles) >= 4 * self._cache_size:
                self._handles.clear()
            path = self.store.verified_chunk(self.entries[ep], self.manifest)  # a stat unless the file changed
            try:
                self._handles[key] = safe_open(str(path), framework="np")
            except Exception as e:
                raise StoreError(f"{path}: cannot open chunk ({e}); run finevln prepare --check") from e
        return self._handles[key]

    def _small(self, ep: int) -> dict[str, np.ndarray]:
        if ep in self._cache:
            self._cache.move_to_end(ep)
            return self._cache[ep]
        f = self._handle(ep)
        arrays = {k: f.get_tensor(k) for k in (*_SMALL, *(k for k in OPTIONAL_CHUNK_ARRAYS if k in f.keys()))}
        self._cache[ep] = arrays
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    def _rows(self, ep: int, name: str, frames: np.ndarray) -> np.ndarray:
        """``name[frames]`` read from the memory-mapped chunk: one contiguous read where the frames
        lie close together (the history), else each frame alone (a slot's future frames may lie
        far apart: reading and converting everything between them would dominate)."""
        sl = self._handle(ep).get_slice(name)
        if len(frames) == 0:
            shape = sl.get_shape()
            return np.zeros((0, *shape[1:]), np.float32)
        lo, hi = int(frames.min()), int(frames.max()) + 1
        if hi - lo <= 2 * len(frames):
            return np.asarray(sl[lo:hi], dtype=np.float32)[frames - lo]
        return np.concatenate([np.asarray(sl[f:f + 1], dtype=np.float32) for f in frames.tolist()])

    # -- samples ---------------------------------------------------------------------------
    def _history_frames(self, t: int) -> np.ndarray:
        if self.history == 0 or t == 0:
            return np.zeros(0, np.int64)
        if self.history_mode == "recent":
            return np.arange(max(0, t - self.history), t)
        return np.unique(np.linspace(0, t - 1, min(self.history, t)).round().astype(np.int64))

    def __getitem__(self, i: int) -> dict[str, Any]:
        ep, t = int(self._ep[i]), int(self._t[i])
        a = self._small(ep)
        S, Np, Df = self.num_slots, self.dims["num_patches"], self.dims["semantic_dim"]
        hist = self._history_frames(t)
        feats = self._rows(ep, "semantic", np.append(hist, t))
        history = np.zeros((self.history, Np, Df), np.float32)
        history_mask = np.zeros(self.history, bool)
        if len(hist):
            history[self.history - len(hist) :] = feats[:-1]
            history_mask[self.history - len(hist) :] = True
        actions = a["actions"]
        last = len(actions) - 1
        chunk = np.full(self.chunk, IGNORE_INDEX, np.int64)
        # a DAgger rollout's chunk holds the expert's own plan from frame t (not the next frames)
        upto = a["action_chunk"][t, : self.chunk] if "action_chunk" in a else actions[t : t + self.chunk]
        chunk[: len(upto)] = upto
        if "trajectory" in a:
            traj, traj_mask = np.zeros((self.chunk, 3), np.float32), np.zeros(self.chunk, bool)
            k = min(self.chunk, a["trajectory"].shape[1])
            traj[:k], traj_mask[:k] = a["trajectory"][t, :k], a["trajectory_mask"][t, :k]
        else:
            traj, traj_mask = relative_waypoints(a["positions"], a["yaws"], t, self.chunk)
        ids = torch.from_numpy(a["instruction_ids"].astype(np.int64))
        sample: dict[str, Any] = {
            "instruction_ids": ids,
            "instruction_mask": torch.ones(len(ids), dtype=torch.bool),
            "history_features": torch.from_numpy(history),
            "history_mask": torch.from_numpy(history_mask),
            "current_features": torch.from_numpy(feats[-1]),
            "landmark_text": torch.from_numpy(a["landmark_text"][:S].astype(np.float32)),
            "landmark_valid": torch.from_numpy(a["landmark_valid"][:S].copy()),
            "current_boxes": torch.from_numpy(a["current_box"][t, :S].copy()),
            "current_boxes_valid": torch.from_numpy(a["current_box_valid"][t, :S].copy()),
            "action": torch.tensor(int(actions[t])),
            "action_chunk": torch.from_numpy(chunk),
            "trajectory": torch.from_numpy(traj),
            "trajectory_mask": torch.from_numpy(traj_mask),
            "stop": torch.tensor(float(actions[t] == 0)),
            "episode_index": torch.tensor(self.global_index[self.entries[ep]["episode_id"]]),
            "step_index": torch.tensor(t),
        }
        if self.with_fine:
            src_ep, src_t = ep, t
            if self.donor is not None:
                src_ep = int(self.donor[ep])
                src_last = self.entries[src_ep]["num_frames"] - 1
                src_t = int(round(t * src_last / last)) if last > 0 else 0
            sample.update({f"fine.{k}": v for k, v in self._fine(src_ep, src_t).items()})
        return sample

    def _fine(self, ep: int, t: int) -> dict[str, Any]:
        a = self._small(ep)
        S = self.num_slots
        frame = a["future_frame"][t, :S].astype(np.int64)
        ok = frame >= 0
        out = {
            "future_patch_mask": torch.from_numpy(a["future_patch_mask"][t, :S] & ok[:, None]),
            "future_box": torch.from_numpy(a["future_box"][t, :S].copy()),
            "positive_valid": torch.tensor(bool(a["positive_frame"][t] >= 0)),
            "episode_index": torch.tensor(self.global_index[self.entries[ep]["episode_id"]]),
            "counterfactual": torch.from_numpy(a["counterfactual"][t].astype(np.float32)),
            "counterfactual_valid": torch.from_numpy(a["counterfactual_valid"][t].copy()),
        }
        if self.targets == "cached":
            # Each distinct future frame read once and kept once (a frame pool, FineTargets.future_frame):
            # no dense (S, Np, D) targets for the empty slots.
            uniq, inv = np.unique(frame[ok], return_inverse=True)
            slot_frame = np.full(S, -1, np.int64)
            slot_frame[ok] = inv
            out["future_semantic"] = torch.from_numpy(self._rows(ep, "semantic", uniq))
            out["future_geometric"] = torch.from_numpy(self._rows(ep, "geometric", uniq))
            out["future_frame"] = torch.from_numpy(slot_frame)
            out["positive"] = torch.from_numpy(a["positive"][t].astype(np.float32))
        else:
            demo = self._demos(self.entries[ep]["episode_id"])
            pos = int(a["positive_frame"][t])
            need = np.unique(np.concatenate([frame[ok], [pos] if pos >= 0 else []]).astype(np.int64))
            lookup = {int(u): k for k, u in enumerate(need)}
            out["frames_key"] = [(ep, int(u)) for u in need]
            out["frames_rgb"] = np.asarray(demo.rgb)[need]
            out["frames_depth"] = np.asarray(demo.depth)[need]
            out["frames_intrinsics"] = np.broadcast_to(np.asarray(demo.intrinsics, np.float64), (len(need), 3, 3))
            out["frames_slot"] = torch.tensor([lookup[int(u)] if u >= 0 else -1 for u in frame])
            out["frames_positive"] = torch.tensor(lookup[pos] if pos >= 0 else -1)
            out["positive_patch_mask"] = torch.from_numpy(a["positive_patch_mask"][t].copy())
        return out


NAV_KEYS = ("history_features", "history_mask", "current_features", "landmark_text", "landmark_valid",
            "current_boxes", "current_boxes_valid", "action", "action_chunk", "trajectory", "trajectory_mask",
            "stop", "episode_index", "step_index")
FINE_KEYS = ("future_patch_mask", "future_semantic", "future_geometric", "future_box", "positive",
             "positive_valid", "episode_index", "counterfactual", "counterfactual_valid")


def collate(samples: list[dict[str, Any]], pad_id: int = 0) -> NavBatch:
    """Stack samples into a ``NavBatch``; instruction ids right-padded with ``pad_id``."""
    return _collate(samples, pad_id)


def collate_with_frames(samples: list[dict[str, Any]], pad_id: int = 0) -> tuple[NavBatch, FutureFrames]:
    """For ``targets="frames"``: the batch (``fine=None``) and its distinct future frames."""
    if "fine.frames_key" not in samples[0]:
        raise ValueError("collate_with_frames needs a dataset built with targets='frames'")
    return _collate(samples, pad_id), _future_frames(samples)


def _collate(samples: list[dict[str, Any]], pad_id: int) -> NavBatch:
    if not samples:
        raise ValueError("collate: empty list of samples")
    li = max(len(s["instruction_ids"]) for s in samples)
    ids = torch.full((len(samples), li), pad_id, dtype=torch.int64)
    mask = torch.zeros((len(samples), li), dtype=torch.bool)
    for b, s in enumerate(samples):
        n = len(s["instruction_ids"])
        ids[b, :n], mask[b, :n] = s["instruction_ids"], s["instruction_mask"]
    fields = {k: torch.stack([s[k] for s in samples]) for k in NAV_KEYS}
    fine = None
    if "fine.future_semantic" in samples[0]:
        if "fine.future_frame" in samples[0]:  # frame pools: concatenated, slot indices offset
            pooled = ("future_semantic", "future_geometric")
            stacked = {k: torch.stack([s[f"fine.{k}"] for s in samples]) for k in FINE_KEYS if k not in pooled}
            offsets = torch.tensor([0] + [len(s["fine.future_semantic"]) for s in samples[:-1]]).cumsum(0)
            frames = torch.stack([s["fine.future_frame"] for s in samples])
            stacked["future_frame"] = torch.where(frames >= 0, frames + offsets[:, None], -1)
            for k in pooled:
                stacked[k] = torch.cat([s[f"fine.{k}"] for s in samples])
            fine = FineTargets(**stacked)
        else:
            fine = FineTargets(**{k: torch.stack([s[f"fine.{k}"] for s in samples]) for k in FINE_KEYS})
    return NavBatch(instruction_ids=ids, instruction_mask=mask, fine=fine, **fields)


def _future_frames(samples: list[dict[str, Any]]) -> FutureFrames:
    fs = [{k[5:]: v for k, v in s.items() if k.startswith("fine.")} for s in samples]
    stack = lambda key: torch.stack([f[key] for f in fs])  # noqa: E731
    keys: dict[tuple[int, int], int] = {}
    rgb, depth, intr = [], [], []
    slot_frame = torch.full((len(fs), len(fs[0]["frames_slot"])), -1, dtype=torch.int64)
    positive = torch.full((len(fs),), -1, dtype=torch.int64)
    for b, f in enumerate(fs):
        local = []
        for k, key in enumerate(f["frames_key"]):
            if key not in keys:  # each distinct frame once per batch
                keys[key] = len(rgb)
                rgb.append(f["frames_rgb"][k])
                depth.append(f["frames_depth"][k])
                intr.append(f["frames_intrinsics"][k])
            local.append(keys[key])
        local_t = torch.tensor(local + [-1], dtype=torch.int64)
        slot_frame[b] = torch.where(f["frames_slot"] >= 0, local_t[f["frames_slot"]], -1)
        positive[b] = local_t[f["frames_positive"]] if f["frames_positive"] >= 0 else -1
    h, w = (rgb[0].shape[:2] if rgb else (1, 1))
    return FutureFrames(
        rgb=np.stack(rgb) if rgb else np.zeros((0, h, w, 3), np.uint8),
        depth=np.stack(depth) if depth else np.zeros((0, h, w), np.float32),
        intrinsics=np.stack(intr) if intr else np.zeros((0, 3, 3)),
        slot_frame=slot_frame, future_patch_mask=stack("future_patch_mask"), future_box=stack("future_box"),
        positive_frame=positive, positive_patch_mask=stack("positive_patch_mask"),
        episode_index=stack("episode_index"), counterfactual=stack("counterfactual"),
        counterfactual_valid=stack("counterfactual_valid"),
    )
