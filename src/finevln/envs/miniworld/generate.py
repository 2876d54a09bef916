"""Generate the embedded benchmark: houses, episodes (routes, instructions) and expert
demonstrations, written in VLN-CE + LeRobot v2.1 layouts (``finevln.datasets.reader`` reads them).

Splits: ``train`` (train houses), ``val_seen`` (new episodes in the train houses) and
``val_unseen`` (new houses). Every episode is one work unit with its own seed; units run in
worker processes (one MiniWorld env each). A unit writes its frames, then its parquet, then a
small record under ``<out>/_generate/`` that marks it finished, each atomically: a rerun skips
finished units and an interruption never leaves a half-written file. When all units are done
the records are merged into the episode files, the scene folders' ``meta/`` and
``dataset.json`` (counts, rejections with reasons, the share of instruction landmarks not
visible at t = 0).
"""

from __future__ import annotations

import multiprocessing as mp
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np

from finevln.core.config import ConfigError, NonNegInt, PosFloat, PosInt, Range, Rule, config_hash, from_dict, to_dict
from finevln.envs.miniworld.houses import HouseConfig
from finevln.envs.miniworld.instructions import InstructionConfig
from finevln.envs.miniworld.routes import RouteConfig
from finevln.envs.miniworld.generate_worker import record_path
from finevln.core.io import atomic_write_json, read_json

SPLITS = ("train", "val_seen", "val_unseen")
_SPLIT_CODE = {"train": 0, "val_seen": 1, "val_unseen": 2}


@dataclass(frozen=True)
class GenerateConfig:
    # The embedded default (what `finevln demo` and results/ use): 60 training houses of 2-3
    # rooms, routes through 1-2 instruction landmarks of at most 14 m (41 expert steps on
    # average); sized so that a 30% budget is data-starved for the CPU-sized policies while
    # the whole chain still runs on 2 cores.
    seed: int = 0
    train_houses: NonNegInt = 60
    train_episodes_per_house: NonNegInt = 12
    # new episodes in the train houses, spread round-robin (episode j: house j % train_houses,
    # its index j // train_houses there): 100, so one episode is 1 SR point, not 5 as with the
    # earlier 20. A root made with 20 grows to 100 in place (GROWABLE): the first 20 and every
    # train / val_unseen file stay byte-identical.
    val_seen_episodes: NonNegInt = 100
    # 10 unseen houses x 10 = 100 val_unseen episodes (results/PROTOCOL.md: a 95% interval of
    # about +-8 SR points on one run's mean SR near 20%, against +-12 with the earlier 5 x 8 = 40)
    val_unseen_houses: NonNegInt = 10
    val_unseen_episodes_per_house: NonNegInt = 10
    width: PosInt = 96
    height: PosInt = 96
    workers: Annotated[int, Range(ge=0, hint="0 runs in this process")] = 2  # worker processes
    success_distance: PosFloat = 1.5  # stored as the goal radius and in dataset.json
    max_steps: Annotated[int, Range(ge=10)] = 500
    # "png" is lossless, so replayed observations equal the stored frames; InternData-N1 itself
    # stores JPEG ("jpg", jpeg_quality)
    rgb_format: Literal["jpg", "png"] = "png"
    jpeg_quality: Annotated[int, Range(ge=1, le=100)] = 95
    max_route_tries: PosInt = 40  # route draws per episode before it is given up (and counted)
    # Counterfactual instructions (a lever to make the policy read its instruction): n > 1 = the
    # training episodes of a house come in groups of n (0..n-1, n..2n-1, ...) that share their
    # start position and heading and go to n different goal landmarks, so from a group's first
    # view only the instruction tells where to go. 1 = every episode draws its own start (the
    # default; val splits are never grouped).
    shared_start: Annotated[int, Range(ge=1, hint="episodes per start pose")] = 1
    house: HouseConfig = field(default_factory=lambda: HouseConfig(max_rooms=3))
    route: RouteConfig = field(default_factory=lambda: RouteConfig(max_landmarks=2, max_length=14.0))
    instructions: InstructionConfig = field(default_factory=InstructionConfig)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("val_seen_episodes", lambda c: not c.val_seen_episodes or c.train_houses > 0,
             "> 0 needs train_houses > 0 (val_seen reuses the train houses)"),
    )

    @classmethod
    def tiny(cls, **overrides: Any) -> "GenerateConfig":
        """A few episodes at 64 x 64 in small houses: seconds, for tests and smoke runs."""
        base = dict(train_houses=2, train_episodes_per_house=2, val_seen_episodes=2, val_unseen_houses=1,
                    val_unseen_episodes_per_house=2, width=64, height=64, workers=0,
                    house=HouseConfig(min_rooms=2, max_rooms=3, min_landmarks=4, max_landmarks=5, max_distractors=2),
                    route=RouteConfig(max_landmarks=3))
        return from_dict(cls, {**base, **overrides}, "generate")  # the presets are checked as a config file is

    @classmethod
    def one_room(cls, **overrides: Any) -> "GenerateConfig":
        """The easier variant (``--preset one_room``): the default's 60 + 10 houses and 720 / 20 / 100
        episodes, but each house is one 5.0-6.5 m room holding 3-5 named landmarks and no
        distractors, and each instruction names one landmark ("Find the yellow ball and stop
        there."), 2.5-8 m away. The policies of this CPU size learn to read these instructions
        from the full training set (results/superseded/budget_table_one_room); on the default houses they do
        not (results/superseded/budget_table/diagnosis.md)."""
        base = dict(house=HouseConfig(min_rooms=1, max_rooms=1, room_size_min=5.0, room_size_max=6.5,
                                      max_entities_per_room=5, min_landmarks=3, max_landmarks=5,
                                      min_distractors=0, max_distractors=0, extra_door_prob=0.0),
                    route=RouteConfig(max_landmarks=1, min_length=2.5, max_length=8.0, other_room_prob=0.0))
        return from_dict(cls, {**base, **overrides}, "generate")  # the presets are checked as a config file is

    def identity(self) -> dict[str, Any]:
        """What determines the data (``workers`` does not)."""
        d = to_dict(self)
        d.pop("workers")
        if d["shared_start"] == 1:  # the default leaves the identity (and every existing root's hash) as before
            d.pop("shared_start")
        return d

    def split_identity(self, split: str) -> dict[str, Any]:
        """What determines one split's episodes, trajectories and houses: the identity without
        the counts that only the other splits depend on (``SPLIT_COUNTS``). Growing val_seen
        leaves the train split's identity, and so its hash, as it was."""
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; known: {', '.join(SPLITS)}")
        others = {k for s, counts in SPLIT_COUNTS.items() if s != split for k in counts} - set(SPLIT_COUNTS[split])
        return {k: v for k, v in self.identity().items() if k not in others}

    def split_hashes(self) -> dict[str, str]:
        """``config_hash`` of each split's identity (``dataset.json``'s ``split_hashes``)."""
        return {s: config_hash(self.split_identity(s)) for s in SPLITS}


# The count fields each split depends on (every other field, e.g. the seed, the houses' and the
# routes' configs, is shared): each episode is its own unit seeded by (split, house, index) and
# each house by its index, so a split's episodes do not depend on the other splits' counts.
SPLIT_COUNTS = {"train": ("train_houses", "train_episodes_per_house", "shared_start"),
                "val_seen": ("train_houses", "val_seen_episodes"),
                "val_unseen": ("val_unseen_houses", "val_unseen_episodes_per_house")}


# The one presets table behind every ``--preset`` (generate, demo, reproduce) and
# ``ensure_pipeline(preset=...)``. The default is called "embedded" everywhere: it is the
# embedded benchmark of docs/benchmark.md and of data/embedded.
PRESETS = {"embedded": GenerateConfig, "tiny": GenerateConfig.tiny, "one_room": GenerateConfig.one_room}
DEFAULT_PRESET = "embedded"
PRESET_HELP = ("embedded: the default benchmark (60 + 10 houses of 2-3 rooms); tiny: a few 64x64 episodes, a "
               "seconds-long smoke run whose numbers mean nothing; one_room: the easier single-room variant")


@dataclass(frozen=True)
class Unit:
    split: str
    scene_id: str
    index: int  # episode index in the scene's trajectory folder for this split
    seed: int
    # a shared-start group (GenerateConfig.shared_start): the seed of its start pose (0 = none),
    # the group's size and this episode's place in it
    start_seed: int = 0
    group_size: int = 1
    member: int = 0

    @property
    def episode_id(self) -> str:
        return f"{self.split}-{self.scene_id}-{self.index:03d}"


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0])


def scene_ids(cfg: GenerateConfig) -> dict[str, tuple[str, int]]:
    """scene id -> (kind, seed); train houses 'house_t###', unseen houses 'house_u###'."""
    out = {f"house_t{i:03d}": ("train", _seed(cfg.seed, 0, i)) for i in range(cfg.train_houses)}
    out.update({f"house_u{i:03d}": ("unseen", _seed(cfg.seed, 1, i)) for i in range(cfg.val_unseen_houses)})
    return out


def plan_units(cfg: GenerateConfig) -> list[Unit]:
    units = []
    for h in range(cfg.train_houses):
        sid = f"house_t{h:03d}"
        n = cfg.shared_start
        units += [Unit("train", sid, k, _seed(cfg.seed, 10, h, k)) if n == 1 else
                  Unit("train", sid, k, _seed(cfg.seed, 10, h, k), _seed(cfg.seed, 13, h, k // n), n, k % n)
                  for k in range(cfg.train_episodes_per_house)]
    # round-robin over the train houses, so the first N of a larger val_seen are the N of a smaller one
    # (the same units and the same order in the episode file)
    for j in range(cfg.val_seen_episodes if cfg.train_houses else 0):
        h, k = j % cfg.train_houses, j // cfg.train_houses
        units.append(Unit("val_seen", f"house_t{h:03d}", k, _seed(cfg.seed, 11, h, k)))
    for h in range(cfg.val_unseen_houses):
        sid = f"house_u{h:03d}"
        units += [Unit("val_unseen", sid, k, _seed(cfg.seed, 12, h, k)) for k in range(cfg.val_unseen_episodes_per_house)]
    return units


# Fields a data root may grow in without regenerating anything: every episode is its own unit
# seeded by (split, house, index) and every house by its index, so more unseen houses, more
# episodes per unseen house or more val_seen episodes (in the train houses, round-robin) add
# units and leave the existing ones (and the train split, the vision tower, the budgets, the
# train store and the pretrained VLM built from it) exactly as they were.
GROWABLE = ("val_unseen_houses", "val_unseen_episodes_per_house", "val_seen_episodes")


def _grows_only(old: dict[str, Any], new: dict[str, Any]) -> bool:
    """True when ``new`` differs from ``old`` only by larger GROWABLE counts."""
    rest_old = {k: v for k, v in old.items() if k not in GROWABLE}
    rest_new = {k: v for k, v in new.items() if k not in GROWABLE}
    return rest_old == rest_new and all(int(new[k]) >= int(old.get(k, 0)) for k in GROWABLE)


def _check_config(root: Path, cfg: GenerateConfig) -> None:
    path = root / "generate_config.json"
    h = config_hash(cfg.identity())
    if path.exists():
        old = read_json(path)
        if old.get("config_hash") != h and _grows_only(old.get("config", {}), cfg.identity()):
            grown = {k: (old["config"].get(k), getattr(cfg, k)) for k in GROWABLE
                     if old["config"].get(k) != getattr(cfg, k)}
            print(f"{root}: growing the data ({'; '.join(f'{k} {a} -> {b}' for k, (a, b) in grown.items())}); "
                  "existing episodes are kept", flush=True)
            atomic_write_json(path, {"config_hash": h, "config": cfg.identity(), "split_hashes": cfg.split_hashes(),
                                     "grown_from": old.get("grown_from", []) + [old.get("config_hash")]})
            return
        if old.get("config_hash") != h:
            from finevln.core.config import differing_fields

            fields = differing_fields(old.get("config", {}), cfg.identity())
            raise ConfigError(
                f"{root} was generated with a different config ({'; '.join(fields) or 'fields unrecorded'}; the "
                "embedded default changed in finevln 0.2: 60 houses x 12 episodes of 2-3 rooms); use another data "
                "directory (finevln generate --out, finevln demo --data), or delete the folder to start over"
            )
        if old.get("split_hashes") != cfg.split_hashes():  # a root from before split identities: recorded now
            atomic_write_json(path, {**old, "split_hashes": cfg.split_hashes()})
        return
    atomic_write_json(path, {"config_hash": h, "config": cfg.identity(), "split_hashes": cfg.split_hashes()})


def generate_dataset(root: str | Path, cfg: GenerateConfig = GenerateConfig(), progress: bool = True) -> dict[str, Any]:
    """Generate (or resume) a data root; returns the ``dataset.json`` summary."""
    from finevln.envs.miniworld.houses import generate_house
    from finevln.datasets.scenes import SceneSpec, save_scene, scene_path

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    from finevln.core.io import clean_stale_tmp

    clean_stale_tmp(root)  # leftovers of a killed run or a full disk
    _check_config(root, cfg)
    for sid, (_, seed) in scene_ids(cfg).items():
        if not scene_path(root, sid).exists():
            save_scene(root, generate_house(sid, seed, cfg.house))
        else:  # an existing spec must be readable (it is what episodes were made in)
            SceneSpec.from_json(read_json(scene_path(root, sid)), where=str(scene_path(root, sid)))
    units = plan_units(cfg)
    todo = [u for u in units if not record_path(root, u).exists()]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(units), initial=len(units) - len(todo), desc="generate", unit="ep", dynamic_ncols=True)
    errors: list[str] = []

    def done(res: dict[str, Any]) -> None:
        if res.get("error"):
            errors.append(res["error"])
        if bar is not None:
            bar.update(1)

    if todo and cfg.workers == 0:
        from finevln.envs.miniworld import generate_worker as w

        w.init_worker(str(root), cfg)
        for u in todo:
            done(w.run_unit(u))
    elif todo:
        from finevln.envs.miniworld import generate_worker as w

        with ProcessPoolExecutor(max_workers=min(cfg.workers, len(todo)), mp_context=mp.get_context("spawn"),
                                 initializer=w.init_worker, initargs=(str(root), cfg)) as pool:
            futures = [pool.submit(w.run_unit, u) for u in todo]
            for fut in as_completed(futures):
                done(fut.result())
    if bar is not None:
        bar.close()
    if errors:
        raise RuntimeError(f"{len(errors)} episode(s) raised (finished ones are kept; rerun to resume): " + "; ".join(errors[:5]))
    return merge(root, cfg, units)


def merge(root: Path, cfg: GenerateConfig, units: list[Unit]) -> dict[str, Any]:
    """Write the episode files, the scene folders' meta/ and dataset.json from the records."""
    from finevln.datasets import lerobot as lr
    from finevln.datasets.vlnce import build_vocab, tokenize, write_split

    summary: dict[str, Any] = {
        "format": "finevln-dataset/1",
        "success_distance": cfg.success_distance,
        "resolution": [cfg.width, cfg.height],
        "config_hash": config_hash(cfg.identity()),
        # one hash per split (GenerateConfig.split_identity): growing one split changes its own
        # hash and config_hash, never another split's
        "split_hashes": cfg.split_hashes(),
        "splits": {},
    }
    for split in SPLITS:
        mine = [u for u in units if u.split == split]
        if not mine:
            continue
        records, failed, rejections = [], Counter(), Counter()
        for u in mine:
            rec = read_json(record_path(root, u))
            rejections.update(rec.get("rejections", {}))
            if rec.get("failed"):
                failed[rec["reason"]] += 1
            else:
                records.append(rec)
        vocab = build_vocab(r["episode"]["instruction"]["instruction_text"] for r in records)
        index = {w: i for i, w in enumerate(vocab)}
        eps = []
        for r in records:
            ep = dict(r["episode"])
            ep["instruction"] = dict(ep["instruction"], instruction_tokens=[index.get(w, 1) for w in tokenize(ep["instruction"]["instruction_text"])])
            eps.append(ep)
        write_split(root, split, eps, {r["episode"]["episode_id"]: r["gt"] for r in records}, vocab)
        by_scene: dict[str, list[dict[str, Any]]] = {}
        for r in records:
            by_scene.setdefault(r["episode"]["scene_id"], []).append(r["meta"])
        for sid, metas in by_scene.items():
            lr.write_scene_meta(root / "trajectories" / split / sid, metas, FEATURES, extra={"finevln": {"split": split, "scene_id": sid}})
        n_lm = sum(len(r["episode"]["landmark_ids"]) for r in records)
        hidden = sum(r["stats"]["landmarks_not_visible_at_start"] for r in records)
        summary["splits"][split] = {
            "episodes": len(records),
            "scenes": len(by_scene),
            "failed": dict(failed),
            "frames": int(sum(r["meta"]["length"] for r in records)),
            "mean_steps": float(np.mean([r["meta"]["length"] for r in records])) if records else 0.0,
            "max_steps": int(max(r["meta"]["length"] for r in records)) if records else 0,
            "mean_path_length": float(np.mean([r["stats"]["path_length"] for r in records])) if records else 0.0,
            "mean_geodesic_distance": float(np.mean([r["episode"]["info"]["geodesic_distance"] for r in records])) if records else 0.0,
            "landmarks_per_episode": {str(k): v for k, v in sorted(Counter(len(r["episode"]["landmark_ids"]) for r in records).items())},
            "instruction_landmarks": n_lm,
            "not_visible_at_start": hidden,
            "share_not_visible_at_start": hidden / n_lm if n_lm else 0.0,
            "route_rejections": dict(rejections),
        }
    atomic_write_json(root / "dataset.json", summary)
    return summary


FEATURES = {
    "action": {"dtype": "int64", "shape": [1], "names": ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]},
    "pose.150cm_0deg": {"dtype": "float64", "shape": [4, 4], "info": "camera-to-world, OpenCV axes (x right, y down, z forward)"},
    "position": {"dtype": "float64", "shape": [3], "info": "agent base [x, 0, z], y up"},
    "yaw": {"dtype": "float64", "shape": [1], "info": "radians, facing (cos yaw, 0, -sin yaw)"},
    "waypoint": {"dtype": "float64", "shape": [3], "info": "expert's continuous target (x, z, yaw)"},
    "distance_to_goal": {"dtype": "float64", "shape": [1], "info": "geodesic, metres"},
    "intrinsics": {"dtype": "float64", "shape": [3, 3]},
    "entity_ids": {"dtype": "int64", "shape": ["E"]},
    "boxes": {"dtype": "float32", "shape": ["E", 4], "info": "pixel xyxy, occlusion-tested; zeros where not visible"},
    "visible": {"dtype": "bool", "shape": ["E"]},
    "observation.images.rgb.150cm_0deg": {"dtype": "image", "info": "episode_XXXXXX_{t}.jpg (or .png)"},
    "observation.images.depth.150cm_0deg": {"dtype": "image", "info": "uint16 PNG, millimetres"},
}

