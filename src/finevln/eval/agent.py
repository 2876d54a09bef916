"""``PolicyAgent``: a trained checkpoint acting in a ``NavEnv`` (what the evaluator drives).

It keeps its own frame history, runs the backbone's own processor's frozen f_enc on each new
frame once (the embedded policies: the vision tower; Qwen2.5-VL: the model directory's own vision
encoder, ``backbone.qwen``, with no embedded tower loaded), and uses
only FINE's inference export (``export_for_inference()``: landmark slots, OAE, QPool and the
S + 1 tokens; no SGAD, no P_imp, no teachers, no world model), never anything that depends on
the future. ``act`` returns a discrete action id, or ``(forward_m, turn_rad, stop)`` for the
continuous policy (its first waypoint through the waypoint controller).
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from finevln.core.config import from_dict
from finevln.core.batch import NavBatch
from finevln.core.actions import Observation
from finevln.train.checkpoint import META_FILE, load_model_weights, resolve_checkpoint
from finevln.train.config import ExperimentConfig, load_saved_experiment
from finevln.core.batch import DataDims


def load_checkpoint_policy(path: str | Path, model_dir: str | Path | None = None
                           ) -> tuple[Path, Any, dict, DataDims, Any]:
    """(checkpoint dir, config, meta, dims, policy with the weights loaded). Raises a one-line
    ``ValueError`` naming the missing and unexpected keys when the weights do not fit the model
    built from the checkpoint's config. ``model_dir``: a Qwen2.5-VL run's model directory on this
    machine (``finevln.eval.exported.with_model_dir``; default the one in its config)."""
    from finevln.eval.exported import require_model_dir, with_model_dir
    from finevln.train.loop import make_policy

    ckpt = resolve_checkpoint(path)
    cfg = with_model_dir(load_saved_experiment(ckpt / "config.json"), model_dir)
    require_model_dir(cfg, ckpt)
    meta = json.loads((ckpt / META_FILE).read_text())
    d = dict(meta["dims"])
    d["grid_hw"] = tuple(d["grid_hw"])
    dims = DataDims(**d)
    policy = make_policy(cfg, dims)
    try:
        load_model_weights(policy, ckpt)
    except RuntimeError as e:  # a shape mismatch: torch's message lists every tensor; keep the first
        first = next((line.strip() for line in str(e).splitlines() if "size mismatch" in line), str(e).splitlines()[0])
        raise ValueError(f"{ckpt / 'model.safetensors'}: does not fit the model built from its config ({first})") from None
    return ckpt, cfg, meta, dims, policy


def load_trained_run(run: str | Path, model_dir: str | Path | None = None) -> tuple[ExperimentConfig, Path, Any, Any, Any]:
    """A finished run for diagnosis: ``(config, checkpoint dir, policy in eval mode with the
    checkpoint's weights, training split, validation split or None)``, from a run directory or
    a checkpoint directory (``load_checkpoint_policy``), with the data the run's config names."""
    from finevln.train.sources import build_datasets

    ckpt, cfg, _, _, policy = load_checkpoint_policy(run, model_dir)
    policy.eval()
    train_set, val_set = build_datasets(cfg)
    return cfg, ckpt, policy, train_set, val_set


def check_checkpoint(path: str | Path, model_dir: str | Path | None = None) -> None:
    """Build the policy of a checkpoint once and load its weights: what eval (in the parent,
    before any worker starts), serve and export call so an incompatible checkpoint is one
    clear error instead of every worker crashing. An exported folder is checked against its
    manifest and its inference-only model. For a processor with its own f_enc (Qwen2.5-VL) the
    processor is built too and checked against the run's dims and recorded identities."""
    from finevln.eval.exported import is_export, load_export_policy

    if is_export(path):
        policy, cfg, dims, _meta, served = load_export_policy(path, model_dir=model_dir)
        recorded = served.get("frame_encoder")
    else:
        ckpt, cfg, meta, dims, policy = load_checkpoint_policy(path, model_dir)
        recorded = recorded_frame_encoder(cfg, meta)
    probe = policy.backbone.processor(cfg.backbone)
    if not probe.needs_vision_tower:
        check_frame_features(probe, dims, str(path))
        check_frame_identity(probe, recorded, str(path))


def backbone_processor(policy: Any, cfg: ExperimentConfig, *, tokenizer: Any = None, tower: Any = None,
                       load_tower: Any = None, device: str | torch.device = "cpu") -> tuple[Any, Any]:
    """(processor, tower or None): the backbone's own processor as training's data was made. One
    that reads the embedded vision tower (``needs_vision_tower``) gets ``tower`` (else
    ``load_tower()``), on ``device``; one with its own f_enc (Qwen2.5-VL: ``backbone.qwen``'s model
    directory and resize) runs it on ``device``, and no tower is loaded or accepted for it."""
    backbone = policy.backbone
    processor = backbone.processor(cfg.backbone, tokenizer=tokenizer)  # without a tower (as train start builds it)
    if processor.needs_vision_tower:
        if tower is None:
            if load_tower is None:
                raise ValueError(f"backbone.name={cfg.backbone.name}: its processor {processor.name!r} reads the "
                                 "embedded vision tower's features; pass the tower it was trained with")
            tower = load_tower()
        tower = tower.to(device).eval()
        return backbone.processor(cfg.backbone, tokenizer=tokenizer, tower=tower), tower
    if tower is not None:
        raise ValueError(f"backbone.name={cfg.backbone.name}: its processor {processor.name!r} computes the frame "
                         f"features with {processor.frame_source}, not with an embedded vision tower; give no tower")
    return backbone.processor(cfg.backbone, tokenizer=processor.tokenizer, device=str(device)), None


def check_frame_features(processor: Any, dims: DataDims, where: str) -> None:
    """The processor's f_enc patch grid and width must be the ones the policy was trained on
    (``dims``); a ``ValueError`` names both."""
    encoder = processor.semantic_encoder
    grid, width = tuple(encoder.grid_hw), int(encoder.feature_dim)
    if width == dims.feature_dim and grid == tuple(dims.grid_hw):
        return
    if processor.needs_vision_tower:
        raise ValueError(f"{where}: trained on {dims.grid_hw} patches of width {dims.feature_dim}, but the vision tower "
                         f"gives {encoder.grid_hw} x {encoder.feature_dim}; pass the tower it was trained with")
    raise ValueError(f"{where}: trained on frame features of {tuple(dims.grid_hw)} patches of width {dims.feature_dim}, "
                     f"but processor {processor.name!r} gives {grid} patches of width {width} ({processor.frame_source}): "
                     "use the model directory and backbone.qwen.image_size it was trained with")


def recorded_frame_encoder(cfg: ExperimentConfig, meta: dict) -> dict | None:
    """The frame features' identities a run was trained on: the checkpoint's ``meta.json``
    (``frame_encoder``: processor, tokenizer, f_enc), else the run's prepared store's manifest
    when it is still there, else None (nothing recorded to check)."""
    if meta.get("frame_encoder"):
        return dict(meta["frame_encoder"])
    if cfg.data.source != "store":
        return None
    from finevln.core.io import read_json

    try:
        manifest = read_json(cfg.data.store_dir() / cfg.data.split / "manifest.json")
    except (OSError, ValueError):
        return None
    from finevln.train.sources.demos import frame_encoder_of_manifest

    return frame_encoder_of_manifest(manifest)


def check_frame_identity(processor: Any, recorded: dict | None, where: str) -> None:
    """For a processor with its own f_enc: the same processor, tokenizer and f_enc (for Qwen2.5-VL
    the vision weights' SHA-256 and the resize; reads the vision weights once) as the run was
    trained on (``recorded``, None = nothing recorded); a ``ValueError`` names both sides."""
    if not recorded or processor.needs_vision_tower:
        return
    made_by = recorded.get("processor")
    if made_by and made_by != processor.name:
        raise ValueError(f"{where}: trained on frame features of processor {made_by!r}, but its backbone's processor is "
                         f"{processor.name!r}")
    if recorded.get("tokenizer") and recorded["tokenizer"] != processor.tokenizer_identity:
        raise ValueError(f"{where}: trained with tokenizer {recorded['tokenizer']}, but {processor.frame_source} comes "
                         f"with {processor.tokenizer_identity}: use the model directory it was trained with (--model-dir)")
    got = processor.semantic_encoder.identity
    if recorded.get("f_enc") and recorded["f_enc"] != got:
        raise ValueError(f"{where}: trained on frame features {recorded['f_enc']}, but {processor.frame_source} gives "
                         f"{got}: use the model directory and backbone.qwen.image_size it was trained with (--model-dir)")


class PolicyAgent:
    def __init__(self, policy: Any, cfg: ExperimentConfig, dims: DataDims, tower: Any = None, *,
                 processor: Any = None, tokenizer: Any = None, text_encoder: Any = None, landmark_parser: str = "gt",
                 device: str | torch.device = "cpu", detector_at_inference: bool = False,
                 stop_threshold: float | None = None,
                 detector_settings: dict | None = None, source: str = "this policy") -> None:
        """``tower``: the embedded vision tower, for a backbone whose processor reads it (None for
        Qwen2.5-VL, whose processor brings its own f_enc); ``processor``: an already built
        ``backbone_processor`` (then ``tower`` is the one it reads, if any)."""
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        self.cfg, self.dims = cfg, dims
        # the backbone's own processor: the same instruction ids and frame features as in training
        if processor is None:
            processor, tower = backbone_processor(policy, cfg, tokenizer=tokenizer, tower=tower, device=self.device)
        self.processor, self.tower = processor, tower
        check_frame_features(processor, dims, source)
        self.fine = policy.fine
        if self.fine is not None and text_encoder is None and self.fine.num_explicit:
            from finevln.encoders.text import MiniLMTextEncoder

            text_encoder = MiniLMTextEncoder()
        self.text_encoder = text_encoder
        self.landmark_parser = landmark_parser
        self._parser = None
        # l_t at test time: the detector's boxes at every observation (the compiled paper,
        # fine.location_cue=detector, the default), or the learned no-box token for the
        # no-detector variant (location_cue=none); detector_at_inference forces detections
        has_slots = self.fine is not None and bool(self.fine.num_explicit)
        if detector_at_inference and not has_slots:
            raise ValueError("detector_at_inference: this checkpoint has no FINE landmark slots (a baseline or an "
                             "implicit-only run), so there is no location token to feed")
        self.detect_boxes = has_slots and (cfg.fine.location_cue == "detector" or detector_at_inference)
        core = getattr(self.fine, "core", self.fine)  # FineInference (exported) or a live FineModule's core
        if self.detect_boxes and core.cfg.location_cue != "detector":
            from dataclasses import replace

            core.cfg = replace(core.cfg, location_cue="detector")
        # the stop decision at test time: the head's own rule (None) or STOP above this probability
        # (``finevln eval --stop-threshold``, chosen on val_seen; the embedded heads only)
        if stop_threshold is not None:
            if not 0.0 < float(stop_threshold) < 1.0:
                raise ValueError(f"stop_threshold={stop_threshold}: a probability in (0, 1)")
            if cfg.backbone.name not in ("discrete", "continuous"):
                raise ValueError(f"stop_threshold: backbone.name={cfg.backbone.name} decides STOP in its text answer; "
                                 "only the embedded heads (discrete, continuous) take a threshold")
        self.stop_threshold = None if stop_threshold is None else float(stop_threshold)
        self._detector = None
        self.detector_settings = detector_settings  # an export's recorded detector (else the store's)
        self.entity_names: dict[int, str] = {}
        self.phrases: list[str] = []
        self.history: deque[torch.Tensor] = deque(maxlen=max(1, dims.history_frames))
        self._episode = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", tower_dir: str | Path | None = None,
                        model_dir: str | Path | None = None, **kwargs: Any) -> "PolicyAgent":
        """``kwargs`` go to the constructor (e.g. ``detector_at_inference=True``). The frame features
        come from the backbone's own processor (``backbone_processor``): the embedded vision tower
        (``tower_dir``, default the run's or the export's copy) is loaded only for a backbone whose
        processor reads it; a Qwen2.5-VL policy reads ``backbone.qwen.model_dir`` (``model_dir``
        replaces it: where that directory lives on this machine), checked against the identities
        the run recorded."""
        from finevln.encoders.vision.tower import load_vision_tower
        from finevln.eval.exported import TOWER_DIR, is_export, load_export_policy

        if is_export(path):  # an exported folder: verified against its manifest, its own tower
            policy, cfg, dims, meta, served = load_export_policy(path, model_dir=model_dir)
            kwargs.setdefault("detector_settings", served.get("detector"))
            default_tower, recorded, where = Path(path) / TOWER_DIR, served.get("frame_encoder"), str(path)
        else:
            ckpt, cfg, meta, dims, policy = load_checkpoint_policy(path, model_dir)
            if policy.fine is not None:
                policy.fine = policy.fine.export_for_inference()  # training-only parts dropped
            default_tower, recorded, where = cfg.data.tower_dir(), recorded_frame_encoder(cfg, meta), str(ckpt)
        processor, tower = backbone_processor(
            policy, cfg, tokenizer=kwargs.pop("tokenizer", None), device=device,
            load_tower=lambda: load_vision_tower(tower_dir or default_tower, device=device))
        if tower is None and tower_dir:
            raise ValueError(f"{where}: backbone.name={cfg.backbone.name} computes its frame features with "
                             f"{processor.frame_source}; it reads no vision tower (tower_dir / --vision-tower)")
        check_frame_features(processor, dims, where)
        check_frame_identity(processor, recorded, where)
        return cls(policy, cfg, dims, tower, processor=processor, landmark_parser=meta.get("landmark_parser", "gt"),
                   device=device, source=where, **kwargs)

    # --- episode state --------------------------------------------------------------------
    def _parse(self, episode: Any) -> list[str]:
        if self._parser is None:
            from finevln.prepare.parsing import ParserConfig, build_parser

            self._parser = build_parser(ParserConfig(name=self.landmark_parser))
        return [str(p) for p in self._parser.parse(episode.instruction, episode)]

    def reset(self, episode: Any, landmark_phrases: Sequence[str] | None = None) -> None:
        """Start an episode: tokenise the instruction, parse and encode its landmark phrases
        (the parse is the one FINE keeps at inference), clear the frame history."""
        from finevln.datasets.instructions import instruction_text

        self._episode = episode
        # what the run was trained to read: the instruction, or the goal code (data.instruction)
        ids = self.processor.instruction_ids(instruction_text(self.cfg.data.instruction, episode))
        self.instruction_ids = torch.as_tensor(ids, dtype=torch.long, device=self.device)[None]
        s = self.dims.num_slots
        self.landmark_text = torch.zeros(1, s, self.dims.text_dim, device=self.device)
        self.landmark_valid = torch.zeros(1, s, dtype=torch.bool, device=self.device)
        self.landmark_ids: list[int] = []
        if self.fine is not None and self.fine.num_explicit:
            phrases = list(landmark_phrases) if landmark_phrases is not None else self._parse(episode)
            phrases = phrases[:s]
            self.phrases = phrases
            if phrases:
                self.landmark_text[0, : len(phrases)] = self.text_encoder.encode(phrases).to(self.device)
                self.landmark_valid[0, : len(phrases)] = True
            if landmark_phrases is None and self.landmark_parser == "gt":
                self.landmark_ids = [int(i) for i in getattr(episode, "landmark_ids", ())][:s]
        self.history.clear()

    def _store_detector(self) -> Any:
        """The detector the training store was prepared with (its recorded settings), if known."""
        from finevln.prepare.detection import DetectorConfig, build_detector
        from finevln.core.io import read_json

        if self.detector_settings:
            return build_detector(from_dict(DetectorConfig, self.detector_settings, "detector"))
        path = self.cfg.data.store_dir() / self.cfg.data.split / "store_config.json"
        try:
            raw = read_json(path)["config"]["detector"]
        except (OSError, KeyError, ValueError):
            return None
        return build_detector(from_dict(DetectorConfig, raw, "detector"))

    def set_scene_entities(self, names_by_id: dict[int, str]) -> None:
        """The current scene's {entity id: name} (the evaluator calls this after each reset); the
        simulator detector matches the parsed phrases against these names."""
        self.entity_names = dict(names_by_id)

    def _current_boxes(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """l_t's boxes at every observation (``detect_boxes``; none for the no-detector variant):
        the simulator's boxes of the ground-truth landmarks (gt parser), or the store's detector's
        boxes of the parsed phrases, as ``finevln prepare`` made them for training. A landmark the
        detector does not find gets the no-box token."""
        s = self.dims.num_slots
        boxes = torch.zeros(1, s, 4, device=self.device)
        valid = torch.zeros(1, s, dtype=torch.bool, device=self.device)
        if not self.detect_boxes:
            return boxes, valid
        h, w = obs.rgb.shape[:2]
        if not self.landmark_ids:
            if not self.phrases:
                return boxes, valid
            from finevln.prepare.detection import DetectionFrame, SimulatorDetector

            if not self.entity_names:
                raise RuntimeError("this FINE policy reads the detector's location cue l_t at every observation "
                                   "(fine.location_cue=detector) and the simulator detector needs the "
                                   "scene's entity names (set_scene_entities; the evaluator passes them for the "
                                   "embedded env); give it a detector, or evaluate the no-detector variant "
                                   "(trained with fine.location_cue=none)")
            self._detector = self._detector or self._store_detector() or SimulatorDetector()
            found = self._detector.detect(DetectionFrame.from_observation(obs, self.entity_names), self.phrases)
            for j, box in enumerate(found):
                if box is not None:
                    b = np.array([box.x0, box.y0, box.x1, box.y1], np.float32) / np.array([w, h, w, h], np.float32)
                    boxes[0, j] = torch.from_numpy(b.clip(0, 1))
                    valid[0, j] = True
            return boxes, valid
        if not obs.has_instance_boxes:
            raise RuntimeError("the gt landmark parser reads the simulator's entity boxes, which this observation "
                               "lacks (a real camera): use a prepared parser (rules, llm) and a detector")
        cols = {int(e): i for i, e in enumerate(obs.entity_ids)}
        for j, ent in enumerate(self.landmark_ids):
            if ent in cols and bool(obs.visible[cols[ent]]):
                b = np.asarray(obs.boxes[cols[ent]], dtype=np.float32) / np.array([w, h, w, h], np.float32)
                boxes[0, j] = torch.from_numpy(b.clip(0, 1))
                valid[0, j] = True
        return boxes, valid

    def fork(self) -> "PolicyAgent":
        """Another agent on the same weights, tower and encoders with its own episode state
        (frame history, instruction, landmarks): one per served session."""
        import copy

        other = copy.copy(self)
        other.history = deque(maxlen=self.history.maxlen)
        other.entity_names, other.phrases, other._episode = {}, [], None
        return other

    def observe_batch(self, obs: Observation, boxes: tuple[torch.Tensor, torch.Tensor] | None = None,
                      features: torch.Tensor | None = None) -> NavBatch:
        """The inference batch (B = 1) for the current observation; updates the history after.
        ``boxes``: l_t's (boxes (1, S, 4) normalised xyxy, valid (1, S)) when the caller has them
        (a robot's own detector); otherwise they come from ``_current_boxes``. ``features``: X_t
        (1, Np, Df) of ``obs.rgb`` when the caller computed it (the server, for several sessions'
        frames at once)."""
        if self._episode is None:
            raise RuntimeError("call reset(episode) before act(obs)")
        if features is None:
            features = self.processor.frame_features(np.asarray(obs.rgb)[None])  # X_t (1, Np, Df), once per frame
        feats = features.to(self.device)
        th, np_, df = self.dims.history_frames, self.dims.num_patches, self.dims.feature_dim
        hist = torch.zeros(1, th, np_, df, device=self.device)
        hmask = torch.zeros(1, th, dtype=torch.bool, device=self.device)
        past = list(self.history)[-th:] if th else []
        if past:
            hist[0, th - len(past):] = torch.stack(past)
            hmask[0, th - len(past):] = True
        boxes, boxes_valid = self._current_boxes(obs) if boxes is None else (b.to(self.device) for b in boxes)
        c = max(1, self.dims.chunk)
        batch = NavBatch(
            instruction_ids=self.instruction_ids, instruction_mask=torch.ones_like(self.instruction_ids, dtype=torch.bool),
            history_features=hist, history_mask=hmask, current_features=feats,
            landmark_text=self.landmark_text, landmark_valid=self.landmark_valid,
            current_boxes=boxes, current_boxes_valid=boxes_valid,
            action=torch.zeros(1, dtype=torch.long, device=self.device),
            action_chunk=torch.zeros(1, c, dtype=torch.long, device=self.device),
            trajectory=torch.zeros(1, c, 3, device=self.device),
            trajectory_mask=torch.zeros(1, c, dtype=torch.bool, device=self.device),
            stop=torch.zeros(1, device=self.device), episode_index=torch.zeros(1, dtype=torch.long, device=self.device),
            step_index=torch.zeros(1, dtype=torch.long, device=self.device),
        )
        if th:
            self.history.append(feats[0])
        return batch

    @torch.no_grad()
    def decide(self, batch: NavBatch) -> int | tuple[float, float, bool]:
        kw = {} if self.stop_threshold is None else {"stop_threshold": self.stop_threshold}
        return self.policy.backbone.to_command(self.policy.act(batch, **kw))

    @torch.no_grad()
    def act(self, obs: Observation) -> int | tuple[float, float, bool]:
        return self.decide(self.observe_batch(obs))
