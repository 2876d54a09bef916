"""The preparation pipeline: demonstrations -> prepared store (``finevln prepare``).

Per episode: parse the instruction's landmarks -> detect them in every frame -> pick the
future frame of every (step, slot) (``targets.py``) -> run the frozen teachers once per
frame (f_enc: policy input and semantic targets; f_geo: geometric targets) -> pool the
positive y -> counterfactual rollouts (``counterfactuals.py``), re-detected with the same
detector and pooled with the same f_enc -> tokenise the instruction, embed the phrases c_j ->
one chunk, written atomically (``store.py``).

Resumable (finished episodes are skipped on rerun, the result is byte-identical),
shardable (``shard=(i, N)`` takes the i-th contiguous block of the split's episodes; under
torchrun the CLI uses RANK / WORLD_SIZE), and every problem with one episode (no landmark,
more landmarks than slots, never visible, nothing detected, a corrupt frame, a malformed
parser answer) is a counted skip or flag, never a crash that loses finished work.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, ClassVar, Literal, Protocol, Sequence

import numpy as np

from finevln.backbones import PROCESSORS
from finevln.backbones.navila.config import NavilaPrepareConfig
from finevln.backbones.qwen2_5_vl.config import QwenPrepareConfig
from finevln.core.config import ConfigError, OneOf, PosInt, Range, Rule, config_hash, to_dict
from finevln.prepare.counterfactuals import CounterfactualConfig, Redetector, episode_counterfactual_frames
from finevln.worldmodels import WORLD_MODELS, SimulatorWorldModel, WorldModel, build_world_model
from finevln.prepare.detection import DetectorConfig
from finevln.core.episodes import Demonstration, Episode
from finevln.prepare.geometry import GeometryTeacherConfig
from finevln.prepare.parsing import ParserConfig
from finevln.prepare.store import SplitStore, code_version
from finevln.prepare.targets import TargetConfig, box_patches, episode_targets, pool_patches
from finevln.prepare.teachers import SemanticTeacher, encode_frames


@dataclass(frozen=True)
class PrepareConfig:
    targets: TargetConfig = field(default_factory=TargetConfig)
    counterfactual: CounterfactualConfig = field(default_factory=CounterfactualConfig)
    parser: ParserConfig = field(default_factory=ParserConfig)  # rules | llm | gt
    detector: DetectorConfig = field(default_factory=DetectorConfig)  # simulator | grounding_dino
    geometry: GeometryTeacherConfig = field(default_factory=GeometryTeacherConfig)  # depth | vggt
    world_model: Annotated[str, OneOf(WORLD_MODELS, "world models", extra=("none",))] = "simulator"  # a key of finevln.worldmodels.WORLD_MODELS, or "none"
    # world_model=learned: the folder `finevln train-world-model` wrote (trained on the budget it serves)
    world_model_path: str | None = None
    # the detector run on rollout frames: "auto" = the episode's detector when the world model gives
    # instance boxes (the simulator) or the detector reads RGB (grounding_dino), else the vision
    # tower's per-patch semantic classes ("tower_semantic"); "same" = always the episode's detector
    rollout_detector: Literal["auto", "same", "tower_semantic"] = "auto"
    # f_enc of the embedded processor: pretrained tower folder; None: <data>/vision_tower (also read by
    # the tower_semantic rollout detector)
    vision_tower: str | None = None
    max_instruction_tokens: Annotated[int, Range(ge=2)] = 128
    teacher_batch_size: PosInt = 64
    # the backbone processor whose instruction ids and frame features (f_enc: policy input and semantic
    # targets) the store holds (finevln.backbones.PROCESSORS): "embedded" (MiniLM ids, the vision tower)
    # or "qwen2_5_vl" (the model directory's tokenizer and its own frozen vision encoder, prepare.qwen)
    # or "navila" (the VILA checkpoint's tokenizer and its own frozen SigLIP layers, prepare.navila)
    processor: Annotated[str, OneOf(PROCESSORS, "processors")] = "embedded"
    qwen: QwenPrepareConfig = field(default_factory=QwenPrepareConfig)  # prepare.processor=qwen2_5_vl only
    navila: NavilaPrepareConfig = field(default_factory=NavilaPrepareConfig)  # prepare.processor=navila only

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("processor", lambda c: not missing_processor_fields(c),
             lambda c: "{} needs prepare.{}: {}".format(c.processor, *missing_processor_fields(c)[0])),
        Rule("world_model", lambda c: c.world_model != "learned" or bool(c.world_model_path),
             "learned needs prepare.world_model_path (--world-model-path): the folder `finevln train-world-model "
             "--data DATA --budget D70 --out DIR` wrote, trained on the budget the store serves"),
    )


def missing_processor_fields(cfg: PrepareConfig) -> list[tuple[str, str]]:
    """(dotted field, hint) of each field the chosen processor needs that ``cfg`` leaves empty."""
    return [(dotted, hint) for dotted, hint in PROCESSORS[cfg.processor].required_prepare_fields.items()
            if not functools.reduce(getattr, dotted.split("."), cfg)]


class DemonstrationSource(Protocol):
    """What ``finevln.datasets.reader.open_dataset(root, split)`` returns."""

    @property
    def episodes(self) -> Sequence[Episode]: ...

    def demonstration(self, episode_id: str) -> Demonstration: ...


@dataclass
class Components:
    """The plug-ins of one preparation run (built by name, or handed in by tests)."""

    parse: Callable[[Episode], list[str]]  # landmark phrases in mention order
    detector: Any  # finevln.prepare.detection.Detector
    semantic: SemanticTeacher  # f_enc
    geometry: Any  # finevln.prepare.geometry.GeometryTeacher
    text_encoder: Any  # finevln.encoders.text.TextEncoder (c_j)
    processor: Any  # the backbone's processor (finevln.backbones.base.Processor): instruction ids
    world_model: WorldModel | None = None
    rollout_detector: Any = None  # the detector on rollout frames; None = ``detector``
    identities: dict[str, str] = field(default_factory=dict)
    recoverable: tuple[type[BaseException], ...] = (ValueError, OSError, KeyError, IndexError)


def parse_with(parser: Any) -> Callable[[Episode], list[str]]:
    """``parser.parse(instruction, episode)`` as the pipeline calls it. A parser that counts a
    failure and returns nothing (the LLM parser with ``on_failure="skip"``) makes the episode
    a counted ``parser_error`` skip instead of a silent "no landmark"."""

    def parse(episode: Episode) -> list[str]:
        counter = getattr(parser, "skipped", None)
        before = sum(counter.values()) if counter is not None else 0
        out = parser.parse(episode.instruction, episode)
        if counter is not None and sum(counter.values()) > before:
            raise EpisodeSkip("parser_error", f"episode {episode.episode_id}: the {parser.name} parser gave no "
                                              f"valid answer ({dict(counter)})")
        return list(out)

    return parse


@functools.lru_cache(maxsize=1)
def _minilm() -> Any:
    """The frozen MiniLM phrase encoder (c_j), loaded once per process (seconds)."""
    from finevln.encoders.text import MiniLMTextEncoder

    return MiniLMTextEncoder()


def build_components(config: PrepareConfig, data_root: str | Path, *, env: Any = None) -> Components:
    """Every plug-in by name from the config: parser, detector, the processor (instruction ids)
    and its f_enc (the embedded processor's: the pretrained vision tower of ``finevln
    pretrain-vision``; the Qwen2.5-VL processor's: the model's own frozen vision encoder), f_geo,
    MiniLM text encoder, world model (the simulator uses ``env``, else builds one for
    ``data_root`` on its first rollout, at the demonstrations' resolution; one MiniWorld env per
    process). The vision tower is loaded only when something reads it."""
    from finevln.prepare.detection import build_detector
    from finevln.prepare.geometry import build_geometry_teacher
    from finevln.prepare.parsing import build_parser
    from finevln.prepare.teachers import VisionTowerTeacher
    from finevln.encoders.vision.tower import load_vision_tower

    tower_dir = Path(config.vision_tower) if config.vision_tower else Path(data_root) / "vision_tower"

    @functools.lru_cache(maxsize=1)
    def load_tower() -> Any:
        try:
            return load_vision_tower(tower_dir)  # identity "vision-tower@<data hash>:<weights hash>"
        except FileNotFoundError as e:
            raise FileNotFoundError(f"{e} (f_enc for prepare: pass --vision-tower DIR or pretrain it first)") from None

    processor = PROCESSORS[config.processor].from_prepare(config, load_tower=load_tower)
    encoder = processor.semantic_encoder  # f_enc: the policy's frame input and the semantic targets
    semantic = VisionTowerTeacher(encoder, identity=encoder.identity)
    if tuple(semantic.grid_hw) != tuple(config.targets.grid_hw):
        raise ConfigError(f"f_enc of the {config.processor} processor ({semantic.identity}) has a "
                          f"{tuple(semantic.grid_hw)} patch grid but targets.grid_hw is {tuple(config.targets.grid_hw)}: "
                          f"set targets.grid_hw={list(semantic.grid_hw)} to match")
    parser = build_parser(config.parser)
    def make(hw: tuple[int, int]) -> Any:
        from finevln.envs import make_env

        return make_env(data_root, width=hw[1], height=hw[0])

    options = {"checkpoint": config.world_model_path} if config.world_model == "learned" else {}
    world_model = (build_world_model(config.world_model, env, env_factory=make, **options)
                   if config.world_model != "none" else None)
    if world_model is not None and hasattr(world_model, "image_hw"):  # a learned model: refuse another resolution
        check_world_model_resolution(world_model, data_root)
    detector = build_detector(config.detector)
    rollout_detector = pick_rollout_detector(config, detector, world_model, load_tower)
    identities = {"parser": f"{parser.name}@{parser.version}", "tokenizer": processor.tokenizer_identity}
    if rollout_detector is not None:
        identities["rollout_detector"] = rollout_detector.identity
    return Components(
        parse=parse_with(parser), detector=detector, semantic=semantic,
        geometry=build_geometry_teacher(config.geometry), text_encoder=_minilm(),
        processor=processor, world_model=world_model, rollout_detector=rollout_detector, identities=identities,
    )


def check_world_model_resolution(world_model: Any, data_root: str | Path) -> None:
    """A learned world model trained for another resolution than the data's is refused
    (naming the fields) before any episode is prepared."""
    import json

    from finevln.worldmodels.learned.checkpoint import check_compatible

    info = Path(data_root) / "dataset.json"
    res = json.loads(info.read_text()).get("resolution") if info.is_file() else None
    if res:  # [width, height]
        check_compatible(dict(world_model.meta, image_hw=list(world_model.image_hw)), (int(res[1]), int(res[0])),
                         getattr(world_model, "source", "world model"))


def pick_rollout_detector(config: PrepareConfig, detector: Any, world_model: Any, tower: Any) -> Any:
    """The detector of the landmark on rollout frames (``prepare.rollout_detector``); None = the
    episode's own detector. ``tower``: the embedded vision tower, or a zero-argument loader of it."""
    from finevln.envs.miniworld.views import SEMANTIC_CLASSES
    from finevln.prepare.detection import TowerSemanticDetector

    if world_model is None or config.rollout_detector == "same":
        return None
    boxes = isinstance(world_model, SimulatorWorldModel)
    if config.rollout_detector == "auto" and (boxes or getattr(detector, "name", "") != "simulator"):
        return None
    return TowerSemanticDetector(tower() if callable(tower) else tower, SEMANTIC_CLASSES)


@dataclass
class PrepareReport:
    split_dir: Path
    done_before: int = 0  # episodes found finished (resumed run)
    prepared: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    skipped_episodes: list[str] = field(default_factory=list)  # ids skipped by this run, in order
    rebuilt: dict[str, str] = field(default_factory=dict)  # existing chunks that differed from their record: why
    bytes_written: int = 0
    frames: int = 0
    manifest: dict | None = None  # set when this run completed the split


def episode_detail(episode_id: str, error: BaseException | str) -> str:
    """``episode X: <problem>``, once: the reader's messages already start with the episode."""
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    for prefix in (f"episode {episode_id}: ", f"episode {episode_id!r}: "):
        if text.startswith(prefix):
            text = text[len(prefix):]
    return f"episode {episode_id}: {text}"


class EpisodeSkip(Exception):
    """An episode that cannot be prepared: ``reason`` is the counted category."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason, self.detail = reason, detail


def shard_block(episodes: Sequence[str], shard: tuple[int, int]) -> list[str]:
    """The i-th of N contiguous blocks (houses stay together: fewer scene rebuilds)."""
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ConfigError(f"shard {i}/{n}: need 0 <= i < N")
    per, extra = divmod(len(episodes), n)
    start = i * per + min(i, extra)
    return list(episodes[start : start + per + (1 if i < extra else 0)])


def detect_landmarks(detector: Any, demo: Demonstration, phrases: list[str]) -> tuple[np.ndarray, np.ndarray, list[int | None]]:
    """Boxes ``(T+1, M, 4)``, visibility ``(T+1, M)`` and, per phrase, the simulator entity
    it matched most often (``None`` for detectors without entity ids)."""
    from finevln.prepare.detection import DetectionFrame

    n, m = demo.num_frames, len(phrases)
    boxes, visible = np.zeros((n, m, 4), np.float32), np.zeros((n, m), bool)
    if m == 0:
        return boxes, visible, []
    with_rgb = getattr(detector, "name", "") != "simulator"
    frames = [DetectionFrame.from_demonstration(demo, t, with_rgb=with_rgb) for t in range(n)]
    sources: list[dict[int, int]] = [{} for _ in range(m)]
    for t, found in enumerate(detector.detect_batch(frames, phrases)):
        for j, box in enumerate(found):
            if box is not None:
                boxes[t, j], visible[t, j] = box.as_array(), True
                for s in box.sources:
                    sources[j][s] = sources[j].get(s, 0) + 1
    entity = [max(c, key=lambda k: (c[k], -k)) if c and getattr(detector, "name", "") == "simulator" else None
              for c in sources]
    return boxes, visible, entity


def detector_redetect(detector: Any, demo: Demonstration) -> Redetector:
    """Re-detection of landmark j(i) in rollout frames with the episode's own detector."""
    from finevln.prepare.detection import DetectionFrame

    names = dict(zip((int(i) for i in demo.entity_ids), demo.entity_names))

    def redetect(rollout, phrase: str, entity_id: int | None) -> tuple[np.ndarray, np.ndarray]:
        n = len(rollout.rgb)
        frames = []
        for i in range(n):
            ids = None if rollout.entity_ids is None else tuple(int(e) for e in rollout.entity_ids)
            frames.append(DetectionFrame(
                rgb=rollout.rgb[i], boxes=None if rollout.boxes is None else rollout.boxes[i],
                visible=None if rollout.visible is None else rollout.visible[i], entity_ids=ids,
                entity_names=None if ids is None else tuple(names.get(e, f"entity {e}") for e in ids),
                source=f"episode {demo.episode.episode_id} counterfactual frame {int(rollout.steps[i])}"))
        boxes, visible = np.zeros((n, 4), np.float32), np.zeros(n, bool)
        for i, (box,) in enumerate(detector.detect_batch(frames, [phrase]) if n else []):
            if box is not None:
                boxes[i], visible[i] = box.as_array(), True
        return boxes, visible

    return redetect


def _frames(demo: Demonstration) -> tuple[np.ndarray, np.ndarray]:
    eid = demo.episode.episode_id
    try:
        rgb, depth = np.asarray(demo.rgb), np.asarray(demo.depth)
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise EpisodeSkip("corrupt_frames", f"episode {eid}: frames cannot be read ({e})") from e
    n = demo.num_frames
    if rgb.ndim != 4 or rgb.shape[0] != n or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise EpisodeSkip("corrupt_frames", f"episode {eid}: RGB is {rgb.dtype}{list(rgb.shape)}, expected uint8 [{n}, H, W, 3]")
    if depth.shape != rgb.shape[:3] or not np.isfinite(depth).all():
        raise EpisodeSkip("corrupt_frames", f"episode {eid}: depth {list(depth.shape)} does not match RGB or is not finite")
    for name in ("positions", "yaws", "boxes", "visible"):
        if len(getattr(demo, name)) != n:
            raise EpisodeSkip("bad_demonstration", f"episode {eid}: {name} has {len(getattr(demo, name))} rows for {n} frames")
    return rgb, depth


def prepare_episode(demo: Demonstration, comps: Components, config: PrepareConfig) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Every array of one chunk (``store.CHUNK_ARRAYS``) and its metadata."""
    tc = config.targets
    S, K, Np = tc.max_slots, config.counterfactual.max_negatives, tc.num_patches
    episode = demo.episode
    rgb, depth = _frames(demo)
    try:
        phrases_all = [str(p) for p in comps.parse(episode)]
    except comps.recoverable as e:
        raise EpisodeSkip("parser_error", f"episode {episode.episode_id}: landmark parser failed ({e})") from e
    phrases = phrases_all[:S]
    image_hw = (int(rgb.shape[1]), int(rgb.shape[2]))
    try:
        boxes, visible, entity_ids = detect_landmarks(comps.detector, demo, phrases)
    except comps.recoverable as e:
        raise EpisodeSkip("detector_error", f"episode {episode.episode_id}: detector failed ({e})") from e
    tg = episode_targets(boxes, visible, image_hw, tc, num_phrases=len(phrases_all))

    semantic = encode_frames(comps.semantic, rgb, config.teacher_batch_size)  # once per frame
    geometric = np.asarray(comps.geometry.patch_features(rgb, depth, demo.intrinsics, tc.grid_hw), np.float32)
    if semantic.shape[1] != Np or geometric.shape[1] != Np:
        raise ConfigError(f"teachers give {semantic.shape[1]} / {geometric.shape[1]} patches; targets.grid_hw "
                          f"{tc.grid_hw} has {Np}: configure the same patch grid")
    pos_src = np.clip(tg.positive_frame, 0, None)
    positive = pool_patches(semantic[pos_src], tg.positive_patch_mask)  # y (T+1, Ds); zeros if none

    n = demo.num_frames
    counterfactual = np.zeros((n, K, semantic.shape[2]), np.float32)
    cf_valid, cf_step = np.zeros((n, K), bool), np.full((n, K), -1, np.int32)
    cf_counts: dict[str, int] = {}
    if comps.world_model is not None and phrases:
        # a DAgger rollout branches off what it executed, from its recorded poses (docs/dagger.md)
        rollout = demo.executed_actions is not None
        continuous = rollout and bool((demo.executed_actions < 0).any())
        ecf = episode_counterfactual_frames(
            demo.executed_actions if rollout else demo.actions, rgb, episode, tg.implicit_slot, tg.positive_frame,
            phrases, entity_ids, comps.world_model, detector_redetect(comps.rollout_detector or comps.detector, demo),
            lambda b: box_patches(b, image_hw, tc.grid_hw, tc.min_patch_coverage), config.counterfactual,
            poses=(demo.positions, demo.yaws) if rollout else None, plans=demo.label_chunks if continuous else None)
        pooled = pool_patches(encode_frames(comps.semantic, ecf.frames, config.teacher_batch_size), ecf.patch_mask)
        ok = ecf.slot_index >= 0
        counterfactual[ok] = pooled[ecf.slot_index[ok]]
        cf_valid, cf_step, cf_counts = ok, ecf.frame_step, ecf.counts

    ids = comps.processor.instruction_ids(episode.instruction)
    text = np.zeros((S, int(comps.text_encoder.dim)), np.float32)
    if phrases:
        text[: len(phrases)] = np.asarray(comps.text_encoder.encode(phrases), np.float32)
    reach = np.full(S, -1, np.int32)
    reach[: len(tg.reach_frame)] = tg.reach_frame
    flags = {"no_landmark": int(not phrases_all), "landmarks_beyond_max_slots": int(len(phrases_all) > S),
             "no_detection_at_all": int(bool(phrases) and not visible.any())}
    arrays = {
        "semantic": semantic, "geometric": geometric, "actions": demo.actions, "positions": demo.positions,
        "yaws": demo.yaws, "instruction_ids": np.asarray(ids), "landmark_text": text,
        "landmark_valid": tg.landmark_valid, "reach_frame": reach, "future_frame": tg.future_frame,
        "future_patch_mask": tg.future_patch_mask, "future_box": tg.future_box, "current_box": tg.current_box,
        "current_box_valid": tg.current_box_valid, "implicit_slot": tg.implicit_slot,
        "positive_frame": tg.positive_frame, "positive_patch_mask": tg.positive_patch_mask, "positive": positive,
        "counterfactual": counterfactual, "counterfactual_valid": cf_valid, "counterfactual_step": cf_step,
        # a DAgger rollout's labels from each visited frame (store.OPTIONAL_CHUNK_ARRAYS)
        "action_chunk": demo.label_chunks, "trajectory": demo.label_trajectory,
        "trajectory_mask": demo.label_trajectory_mask,
    }
    meta = {"num_frames": n, "image_hw": list(image_hw), "phrases": phrases, "phrases_parsed": phrases_all,
            "entity_ids": entity_ids, "target_stats": tg.stats.to_dict(), "counterfactual_counts": cf_counts,
            "episode_counts": flags, "scene_id": episode.scene_id}
    return arrays, meta


# Settings that change how the work is done but not its result: left out of the config hash,
# so that resuming with another batch size, device, timeout or cache path is allowed. (The
# world model's folder and the rollout detector choice are represented by their identities,
# which are hashed: the weights' SHA-256 and the detector used on rollout frames.)
# ``qwen`` and ``navila`` too: the model directory is represented by the tokenizer's and vision encoder's identities
# (hashed, the resize included) and max_pixels is only a limit; embedded stores hash as before.
OPERATIONAL = {"teacher_batch_size": None, "world_model_path": None, "rollout_detector": None, "qwen": None, "navila": None, "parser": ("cache", "timeout_s", "retries", "backoff_s", "api_key_env",
               "on_failure"), "detector": ("device", "batch_size"), "geometry": ("device", "batch_size")}


def hashed_config(cfg: dict[str, Any]) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in cfg.items()}
    for key, sub in OPERATIONAL.items():
        if sub is None:
            out.pop(key, None)
        else:
            for name in sub:
                out.get(key, {}).pop(name, None)
    return out


def store_record(config: PrepareConfig, comps: Components, data_root: str | Path, episodes: list[str]) -> dict[str, Any]:
    identities = dict(sorted(comps.identities.items()))
    identities.setdefault("semantic_teacher", comps.semantic.identity)
    identities.setdefault("geometry_teacher", str(getattr(comps.geometry, "identity", type(comps.geometry).__name__)))
    identities.setdefault("detector", str(getattr(comps.detector, "identity", type(comps.detector).__name__)))
    identities.setdefault("text_encoder", str(getattr(comps.text_encoder, "identity", type(comps.text_encoder).__name__)))
    identities.setdefault("world_model", comps.world_model.identity if comps.world_model is not None else "none")
    cfg = to_dict(config)
    return {
        "config": cfg,
        "config_hash": config_hash({"config": hashed_config(cfg), "identities": identities}),
        "identities": identities,
        "code_version": code_version(),
        "data_root": str(data_root),
        "dims": {"max_slots": config.targets.max_slots, "num_patches": config.targets.num_patches,
                 "grid_hw": list(config.targets.grid_hw), "semantic_dim": int(comps.semantic.dim),
                 "geometric_dim": int(comps.geometry.dim), "text_dim": int(comps.text_encoder.dim),
                 "max_negatives": config.counterfactual.max_negatives},
        "episodes": episodes,
    }


def prepare_split(source: DemonstrationSource, out: str | Path, split: str, config: PrepareConfig,
                  comps: Components, *, shard: tuple[int, int] = (0, 1), wait: bool = False,
                  **kwargs: Any) -> PrepareReport:
    """``_prepare_split`` under a lock: an unsharded run holds ``out/split`` exclusively, so a
    second unsharded prepare of the same split is refused (``LockedError`` naming the holder's
    pid) or, with ``wait``, waits and then finds the work done. Shards of one run write
    disjoint episodes and are not locked against each other."""
    if shard[1] != 1:
        return _prepare_split(source, out, split, config, comps, shard=shard, **kwargs)
    from finevln.core.locks import output_lock

    with output_lock(Path(out) / split, f"finevln prepare {split}", wait=wait, log=print):
        return _prepare_split(source, out, split, config, comps, shard=shard, **kwargs)


def _prepare_split(
    source: DemonstrationSource,
    out: str | Path,
    split: str,
    config: PrepareConfig,
    comps: Components,
    *,
    data_root: str | Path = "",
    shard: tuple[int, int] = (0, 1),
    progress: bool = True,
    max_episodes: int | None = None,
    retry_skipped: bool = False,
) -> PrepareReport:
    """Prepare this shard's episodes of ``split`` into ``out/split``; write the manifest if the
    split is then complete. ``max_episodes`` stops early (the rest is done by a rerun);
    ``retry_skipped`` prepares again the episodes recorded as skipped (e.g. after fixing an
    LLM endpoint or a corrupt file)."""
    all_ids = [e.episode_id for e in source.episodes]
    if len(set(all_ids)) != len(all_ids):
        raise ValueError(f"{data_root or 'source'}: split {split!r} has duplicate episode ids")
    store = SplitStore(out, split)
    record = store.begin(store_record(config, comps, data_root, all_ids))
    mine = shard_block(all_ids, shard)
    if retry_skipped:
        for episode_id in mine:
            if store.skip_path(episode_id).exists() and not store.chunk_path(episode_id).exists():
                store.skip_path(episode_id).unlink()
    rebuilt = store.untrusted_chunks(mine)  # prepared again, never listed as they are
    for episode_id, problem in rebuilt.items():
        store.discard(episode_id)
        print(f"prepare {split}: rebuilding {store.chunk_path(episode_id)} ({problem})", file=sys.stderr)
    todo = [e for e in mine if not store.is_done(e)]
    report = PrepareReport(split_dir=store.dir, done_before=len(mine) - len(todo), rebuilt=rebuilt)
    if max_episodes is not None:
        todo = todo[:max_episodes]
    from tqdm import tqdm

    bar = tqdm(todo, desc=f"prepare {split} shard {shard[0]}/{shard[1]}", unit="ep", disable=not progress)
    for episode_id in bar:
        try:
            try:
                demo = source.demonstration(episode_id)
            except (OSError, ValueError, KeyError) as e:
                raise EpisodeSkip("unreadable_demonstration", episode_detail(episode_id, e)) from e
            arrays, meta = prepare_episode(demo, comps, config)
        except EpisodeSkip as skip:
            store.write_skip(episode_id, skip.reason, skip.detail)
            report.skipped[skip.reason] = report.skipped.get(skip.reason, 0) + 1
            report.skipped_episodes.append(episode_id)
            bar.write(f"skipped {skip.detail}") if progress else None
            continue
        meta["config_hash"] = record["config_hash"]
        report.bytes_written += store.write_episode(episode_id, arrays, meta)
        report.prepared += 1
        report.frames += int(meta["num_frames"])
    report.manifest = store.finalize()
    return report
