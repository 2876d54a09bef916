"""The two data sources built from a demonstrations directory:

- ``StoreDataset``: the prepared store (``finevln prepare``) through ``finevln.train.sources.store``;
  the source of record for every reported run.
- ``DemonstrationDataset``: built in memory from the demonstrations and the backbone's own
  processor's frozen f_enc (the embedded policies: the vision tower; Qwen2.5-VL: the model
  directory's own vision encoder, ``backbone.qwen``, and no tower is loaded), with the same
  library functions the preparation uses (future-frame selection ``episode_targets``,
  ``pool_patches``, the depth geometry teacher), ground-truth landmark phrases and the
  simulator's boxes, and no counterfactual negatives. f_enc runs once per frame. For quick runs
  and tests before a store exists.

Both restrict the training split to the configured budget (``budgets_<split>.json``, written
next to the data on first use) so baseline and FINE read the identical subset.
"""

from __future__ import annotations

import sys
from typing import Any, Sequence

import numpy as np
import torch

from finevln.core.config import ConfigError, from_dict
from finevln.datasets.budgets import ensure_budgets, load_budget
from finevln.core.episodes import Demonstration
from finevln.core.actions import Action
from finevln.core.batch import DataDims
from finevln.train.sources.base import Sample, action_chunk, collate_samples, count_actions, history_window



def budget_episode_ids(cfg: Any, episodes: Sequence[Any]) -> list[str] | None:
    """Episode ids of ``cfg.data.budget`` (None = all), drawing the split file if needed."""
    if not cfg.data.budget:
        return None
    ensure_budgets(cfg.data.root, [(e.episode_id, e.scene_id) for e in episodes], split=cfg.data.split)
    return load_budget(cfg.data.root, cfg.data.budget, split=cfg.data.split)


class StoreDataset:
    """``NavDataset`` view of ``finevln.train.sources.store.PreparedDataset`` (its samples, collate,
    ``data_dims()`` and ``action_counts()``), plus the parser the store was prepared with."""

    def __init__(self, prepared: Any, provider: Any = None, instructions: dict[str, torch.Tensor] | None = None) -> None:
        """``instructions``: episode id -> instruction ids that replace the store's (the
        goal-code control, ``data.instruction``); None keeps the store's."""
        from finevln.train.sources.store import collate, collate_with_frames

        self.prepared = prepared
        self.instructions = instructions
        # what made the frame features (recorded in the checkpoint's meta; the agent checks it)
        self.frame_encoder = frame_encoder_of_manifest(prepared.manifest)
        self.provider = provider  # an OnlineTargetProvider when the samples carry future frames
        self._collate_frames = collate_with_frames
        parser = prepared.manifest.get("config", {}).get("parser", "rules")  # a ParserConfig dict
        self.landmark_parser = str(parser.get("name", "rules") if isinstance(parser, dict) else parser)
        self._collate = collate
        self.dims = prepared.data_dims
        if provider is not None:  # the provider completes every batch's FineTargets
            from dataclasses import replace

            self.dims = replace(self.dims, has_fine_targets=True)

    def __len__(self) -> int:
        return len(self.prepared)

    def __getitem__(self, index: int) -> dict:
        sample = self.prepared[index]
        if self.instructions is not None:
            ids = self.instructions[self.prepared.entries[int(self.prepared._ep[index])]["episode_id"]]
            sample = {**sample, "instruction_ids": ids, "instruction_mask": torch.ones(len(ids), dtype=torch.bool)}
        return sample

    def target_sample(self, index: int) -> dict:
        """Sample ``index`` with its FINE targets as ``fine.<field>`` (for the teacher statistics)."""
        if self.provider is None:
            return self[index]
        fine = self.collate([self[index]]).fine
        return {f"fine.{name}": getattr(fine, name)[0] for name in ("future_patch_mask", "future_semantic",
                                                                     "future_geometric")}

    def collate(self, samples: list) -> Any:
        if self.provider is None:
            return self._collate(samples)
        batch, frames = self._collate_frames(samples)
        batch.fine = self.provider.targets(batch, frames)  # frozen teachers on this batch's future frames
        return batch

    def action_counts(self) -> torch.Tensor:
        return self.prepared.action_counts()


def instruction_ids_of(cfg: Any, split: str, processor: Any) -> dict[str, torch.Tensor] | None:
    """Episode id -> the instruction ids a ``data.instruction`` other than ``original`` reads
    (the goal code, ``finevln.datasets.instructions``) for ``split``; None for ``original``."""
    if cfg.data.instruction == "original":
        return None
    from finevln.datasets.instructions import instruction_text
    from finevln.datasets.reader import open_dataset

    return {e.episode_id: torch.as_tensor(processor.instruction_ids(instruction_text(cfg.data.instruction, e)),
                                          dtype=torch.long) for e in open_dataset(cfg.data.root, split).episodes}


def store_sample_kwargs(cfg: Any) -> dict[str, Any]:
    """``PreparedDataset``'s sample settings for the run ``cfg`` (slots, history, chunk, FINE's targets)."""
    return dict(num_slots=cfg.fine.num_slots, history=cfg.backbone.vlm.history_frames, chunk=cfg.chunk,
                shuffled_future=cfg.fine.method == "placebo", with_fine=cfg.fine.trains_aux, seed=cfg.train.seed)


def build_store_datasets(cfg: Any):
    from finevln.train.sources.store import PreparedDataset
    from finevln.prepare.store import SplitStore

    with_fine = cfg.fine.trains_aux
    store = cfg.data.store_dir()
    ids = None
    if cfg.data.budget:
        from finevln.datasets.reader import open_dataset

        ids = budget_episode_ids(cfg, open_dataset(cfg.data.root, cfg.data.split).episodes)
        have = set(e["episode_id"] for e in SplitStore(store, cfg.data.split).manifest()["episodes"])
        missing = [e for e in ids if e not in have]
        if missing:
            print(f"finevln train: {len(missing)} of {len(ids)} {cfg.data.budget} episodes were skipped by prepare "
                  f"(see {store}/{cfg.data.split}/manifest.json); training on the other {len(ids) - len(missing)}",
                  file=sys.stderr)
            ids = [e for e in ids if e in have]
    if cfg.data.max_episodes:
        base = ids if ids is not None else [e["episode_id"] for e in SplitStore(store, cfg.data.split).manifest()["episodes"]]
        ids = list(base)[: cfg.data.max_episodes]
    kw = store_sample_kwargs(cfg)
    from finevln.backbones import BACKBONES

    processor = BACKBONES[cfg.backbone.name].processor(cfg.backbone)  # the backbone's own, without a tower
    check_store_processor(SplitStore(store, cfg.data.split), cfg.backbone.name, processor)
    provider = None
    if with_fine and cfg.data.targets == "online":
        if processor.semantic_encoder is not None:  # the processor brings its own f_enc (Qwen2.5-VL)
            raise ConfigError(f"data.targets=online recomputes f_enc with the embedded vision tower, but the store "
                              f"{store}'s f_enc is processor {processor.name!r}'s own vision encoder: use "
                              "data.targets=cached (the store holds that f_enc for every frame)")
        kw["targets"] = "frames"
        provider = online_provider(cfg, store)
    train = StoreDataset(PreparedDataset(store, cfg.data.split, episode_ids=ids, **kw), provider,
                         instruction_ids_of(cfg, cfg.data.split, processor))
    val = None
    if cfg.data.val_split and (store / cfg.data.val_split / "manifest.json").is_file():
        check_store_processor(SplitStore(store, cfg.data.val_split), cfg.backbone.name, processor)
        kw["shuffled_future"] = False
        val = StoreDataset(PreparedDataset(store, cfg.data.val_split, **kw), provider,
                           instruction_ids_of(cfg, cfg.data.val_split, processor))
    return train, val


def frame_encoder_of_manifest(manifest: dict) -> dict:
    """{processor, tokenizer, f_enc}: the identities of a store's instruction ids and frame features."""
    identities = manifest.get("identities", {})
    return {"processor": str(manifest.get("config", {}).get("processor", "embedded")),
            "tokenizer": identities.get("tokenizer"), "f_enc": identities.get("semantic_teacher")}


def check_store_processor(split: Any, backbone: str, processor: Any) -> None:
    """A store is read only by a backbone of the processor that made it (``prepare.processor``;
    stores from before that field are the embedded processor's): the same processor name, the same
    tokenizer (instruction ids) and, for a processor with its own f_enc (Qwen2.5-VL: the vision
    weights' hash and the resize), the same f_enc; anything else is refused here, at train start,
    naming both sides. ``split``: a ``SplitStore``; ``processor``: the backbone's (no tower)."""
    manifest = split.manifest()
    where = split.manifest_path
    made_by = str(manifest.get("config", {}).get("processor", "embedded"))
    identities = manifest.get("identities", {})
    if made_by != processor.name:
        raise ConfigError(
            f"{where}: the store was prepared with processor {made_by!r} (prepare.processor, tokenizer "
            f"{identities.get('tokenizer', '?')}), but backbone.name={backbone} reads processor {processor.name!r} "
            f"(tokenizer {processor.tokenizer_identity}): prepare a store for it with `finevln prepare --processor "
            f"{processor.name} ...` (docs/qwen2_5_vl.md), or train a backbone of processor {made_by!r}")
    stored = identities.get("tokenizer")
    if stored is not None and stored != processor.tokenizer_identity:
        raise ConfigError(
            f"{where}: the store's instruction ids come from tokenizer {stored}, but backbone.name={backbone}'s "
            f"processor {processor.name!r} uses {processor.tokenizer_identity} (another model directory?): prepare "
            "the store with the model directory the backbone loads")
    encoder = processor.semantic_encoder  # None for the embedded processor without its tower
    if encoder is not None and identities.get("semantic_teacher") != encoder.identity:
        raise ConfigError(
            f"{where}: the store's f_enc is {identities.get('semantic_teacher')}, but backbone.name={backbone}'s "
            f"processor {processor.name!r} gives {encoder.identity} (another vision encoder or image_size): prepare "
            "the store with the backbone's model directory and image_size (prepare.qwen = backbone.qwen)")


def online_provider(cfg: Any, store: Any) -> Any:
    """``OnlineTargetProvider`` with the teachers the store was prepared with: f_enc = the vision
    tower of ``data.vision_tower``, f_geo = the store's recorded geometry-teacher settings."""
    from finevln.core.config import from_dict
    from finevln.core.io import read_json
    from finevln.encoders.vision.tower import load_vision_tower
    from finevln.prepare.geometry import GeometryTeacherConfig, build_geometry_teacher
    from finevln.prepare.teachers import OnlineTargetProvider, VisionTowerTeacher

    path = store / cfg.data.split / "store_config.json"
    try:
        geometry = from_dict(GeometryTeacherConfig, read_json(path)["config"]["geometry"], "geometry")
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"{path}: no geometry-teacher settings for data.targets=online ({e})") from None
    tower = load_vision_tower(cfg.data.tower_dir())
    return OnlineTargetProvider(VisionTowerTeacher(tower, identity="vision-tower"), build_geometry_teacher(geometry))


class DemonstrationDataset:
    """In-memory ``NavDataset`` from demonstrations (see the module docstring)."""

    def __init__(self, demos: Sequence[Demonstration], tower: Any, *, num_slots: int, history_frames: int,
                 chunk: int, future_offset: int = 10, max_instruction_tokens: int = 64, with_fine: bool = True,
                 processor: Any = None, text_encoder: Any = None, geometry: Any = None,
                 instruction: str = "original") -> None:
        """``tower``: f_enc (``grid_hw``, ``feature_dim``): the embedded vision tower, or the
        processor's own ``semantic_encoder`` (Qwen2.5-VL); ``processor`` computes the features;
        ``instruction``: what the policy reads (``data.instruction``)."""
        from finevln.datasets.instructions import instruction_text
        from finevln.prepare.targets import TargetConfig, episode_targets, pool_patches

        if not demos:
            raise ValueError("no demonstrations to train on")
        if processor is None:  # the embedded policies' processor (MiniLM ids, f_enc features)
            from finevln.backbones.small_vlm.processor import SmallVLMProcessor

            processor = SmallVLMProcessor(max_instruction_tokens, tower=tower)
        if text_encoder is None:
            from finevln.encoders.text import MiniLMTextEncoder

            text_encoder = MiniLMTextEncoder()
        if geometry is None and with_fine:
            from finevln.prepare.geometry import build_geometry_teacher

            geometry = build_geometry_teacher()
        grid = tuple(tower.grid_hw)
        self.landmark_parser = "gt"  # ground-truth phrases, simulator boxes
        self.frame_encoder = {"processor": processor.name, "tokenizer": processor.tokenizer_identity,
                              "f_enc": getattr(tower, "identity", None)}
        self.num_slots, self.history_frames, self.chunk, self.with_fine = num_slots, history_frames, chunk, with_fine
        self.dims = DataDims(feature_dim=tower.feature_dim, grid_hw=grid, text_dim=int(text_encoder.dim),
                             semantic_dim=tower.feature_dim, geometric_dim=int(geometry.dim) if geometry else 1,
                             num_slots=num_slots, history_frames=history_frames, chunk=chunk, has_fine_targets=with_fine)
        target_cfg = TargetConfig(future_offset=future_offset, max_slots=num_slots, grid_hw=grid)
        self.episodes: list[dict[str, Any]] = []
        for demo in demos:
            ep = demo.episode
            rgb = np.asarray(demo.rgb)
            if len(rgb) != demo.num_frames:
                raise ValueError(f"episode {ep.episode_id}: {len(rgb)} frames but {demo.num_frames} actions")
            feats = processor.frame_features(rgb).to(torch.float16)  # f_enc once per frame
            ids = processor.instruction_ids(instruction_text(instruction, ep))
            columns = {int(e): i for i, e in enumerate(demo.entity_ids)}
            lm_cols = [columns[i] for i in ep.landmark_ids if i in columns]
            names = [ep.landmark_names[k] for k, i in enumerate(ep.landmark_ids) if i in columns] \
                if ep.landmark_names else [demo.entity_names[c] for c in lm_cols]
            boxes = demo.boxes[:, lm_cols] if lm_cols else np.zeros((demo.num_frames, 0, 4), np.float32)
            visible = demo.visible[:, lm_cols] if lm_cols else np.zeros((demo.num_frames, 0), bool)
            targets = episode_targets(boxes, visible, rgb.shape[1:3], target_cfg, num_phrases=len(names))
            text = torch.zeros(num_slots, self.dims.text_dim)
            if names:
                text[: min(num_slots, len(names))] = text_encoder.encode(names[:num_slots])
            record = dict(features=feats, actions=np.asarray(demo.actions, np.int64), positions=demo.positions,
                          yaws=demo.yaws, instruction=torch.as_tensor(ids, dtype=torch.long), text=text,
                          targets=targets, episode_id=ep.episode_id)
            if with_fine:
                record["geometric"] = torch.from_numpy(
                    geometry.patch_features(rgb, np.asarray(demo.depth), demo.intrinsics, grid)).to(torch.float16)
                pos_frames = np.clip(targets.positive_frame, 0, None)
                record["positive"] = torch.from_numpy(pool_patches(feats.float().numpy()[pos_frames],
                                                                   targets.positive_patch_mask))
            self.episodes.append(record)
        self.index = [(e, t) for e, r in enumerate(self.episodes) for t in range(len(r["actions"]))]

    def __len__(self) -> int:
        return len(self.index)

    def collate(self, samples: list[Sample]):
        return collate_samples(samples)

    def action_counts(self) -> torch.Tensor:
        return count_actions([r["actions"] for r in self.episodes])

    def __getitem__(self, index: int) -> Sample:
        from finevln.core.motion import relative_waypoints

        e, t = self.index[index]
        r = self.episodes[e]
        tg = r["targets"]
        hist, hmask = history_window(r["features"], t, self.history_frames)
        traj, tmask = relative_waypoints(r["positions"], r["yaws"], t, self.chunk)
        sample = {
            "instruction_ids": r["instruction"], "instruction_mask": torch.ones(len(r["instruction"]), dtype=torch.bool),
            "history_features": hist, "history_mask": hmask, "current_features": r["features"][t].float(),
            "landmark_text": r["text"], "landmark_valid": torch.from_numpy(tg.landmark_valid.copy()),
            "current_boxes": torch.from_numpy(tg.current_box[t].copy()),
            "current_boxes_valid": torch.from_numpy(tg.current_box_valid[t].copy()),
            "action": torch.tensor(int(r["actions"][t])), "action_chunk": action_chunk(r["actions"], t, self.chunk),
            "trajectory": torch.from_numpy(traj), "trajectory_mask": torch.from_numpy(tmask),
            "stop": torch.tensor(float(r["actions"][t] == Action.STOP)),
            "episode_index": torch.tensor(e), "step_index": torch.tensor(t),
        }
        if self.with_fine:
            frames = tg.future_frame[t]
            ok = frames >= 0
            src = np.clip(frames, 0, None)
            sample.update({
                "fine.future_patch_mask": torch.from_numpy(tg.future_patch_mask[t] & ok[:, None]),
                "fine.future_semantic": r["features"][src].float() * torch.from_numpy(ok)[:, None, None],
                "fine.future_geometric": r["geometric"][src].float() * torch.from_numpy(ok)[:, None, None],
                "fine.future_box": torch.from_numpy(tg.future_box[t].copy()),
                "fine.positive": r["positive"][t], "fine.positive_valid": torch.tensor(bool(tg.positive_frame[t] >= 0)),
                "fine.episode_index": torch.tensor(e),
                "fine.counterfactual": torch.zeros(0, self.dims.semantic_dim),
                "fine.counterfactual_valid": torch.zeros(0, dtype=torch.bool),
            })
        return sample


def build_demonstration_datasets(cfg: Any):
    """The backbone's own processor makes the frame features, as for a prepared store: the
    embedded policies read the vision tower (``data.vision_tower``); a Qwen2.5-VL backbone reads
    its model directory's own vision encoder (``backbone.qwen.model_dir``, ``image_size``; no
    tower is loaded), the frame input the agent then feeds it at evaluation."""
    from finevln.datasets.reader import open_dataset
    from finevln.encoders.vision.tower import load_vision_tower

    from finevln.backbones import BACKBONES
    from finevln.encoders.text import MiniLMTextEncoder

    backbone = BACKBONES[cfg.backbone.name]
    processor = backbone.processor(cfg.backbone)  # without a tower
    if processor.needs_vision_tower:
        tower = load_vision_tower(cfg.data.tower_dir())
        processor = backbone.processor(cfg.backbone, tower=tower)
    else:  # its own f_enc (grid_hw and feature_dim from the model directory's config)
        tower = processor.semantic_encoder
    with_fine = cfg.fine.trains_aux
    kw = dict(num_slots=cfg.fine.num_slots, history_frames=cfg.backbone.vlm.history_frames, chunk=cfg.chunk,
              future_offset=cfg.data.future_offset, max_instruction_tokens=cfg.backbone.vlm.max_instruction_tokens,
              with_fine=with_fine, instruction=cfg.data.instruction)
    kw.update(processor=processor, text_encoder=MiniLMTextEncoder())

    def demos_of(split: str, ids: list[str] | None) -> list[Demonstration]:
        ds = open_dataset(cfg.data.root, split)
        wanted = ids if ids is not None else [e.episode_id for e in ds.episodes]
        if cfg.data.max_episodes:
            wanted = wanted[: cfg.data.max_episodes]
        return [ds.demonstration(i) for i in wanted]

    train_eps = open_dataset(cfg.data.root, cfg.data.split).episodes
    train = DemonstrationDataset(demos_of(cfg.data.split, budget_episode_ids(cfg, train_eps)), tower, **kw)
    val = None
    if cfg.data.val_split:
        try:
            val = DemonstrationDataset(demos_of(cfg.data.val_split, None), tower, **kw)
        except FileNotFoundError:
            val = None
    return train, val
