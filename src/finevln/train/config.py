"""The experiment config: one YAML file (``experiments/*.yaml``, ``base:`` composes files) plus
dotted overrides, resolved into frozen dataclasses: data, backbone, fine, train."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from finevln.backbones import BACKBONES
from finevln.backbones.config import BackboneConfig
from finevln.core.config import ConfigError, apply_overrides, dict_differences, from_dict, load_yaml, to_dict
from finevln.envs import EnvSection
from finevln.fine.config import FineConfig
from finevln.qa_pretraining.config import GroundingConfig
from finevln.train.dagger.config import DaggerConfig
from finevln.train.sources import DATA_SOURCES

PRECISIONS = ("auto", "fp32", "bf16")
DEVICES = ("auto", "cpu", "cuda")
STRATEGIES = ("ddp", "fsdp")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 0  # optimisation steps; 0 = derive from epochs (the paper fixes epochs per budget)
    epochs: float = 2.0
    batch_size: int = 32  # global batch: split evenly over torchrun ranks
    lr_lm: float = 5e-4  # language model, projector, embeddings, action head
    # the backbone's vision encoder (its "vision" parameter group); 0 = frozen. The embedded policies
    # read f_enc features computed once per frame and have no such group (paper: 5e-6 for Qwen2.5-VL)
    lr_vision: float = 0.0
    lr_fine: float = 5e-4  # FINE's modules and the head's FINE readout
    # the backbone's "projector" group where it has one (NaVILA's mm_projector); 0 = lr_lm
    lr_projector: float = 0.0
    # the backbone's "head" group where it has one (the embedded policies' action head, new at
    # fine-tuning while the VLM may come pretrained); 0 = lr_lm
    lr_head: float = 0.0
    warmup_steps: int = 50  # linear warm-up, then cosine decay to min_lr_ratio * peak
    min_lr_ratio: float = 0.1
    weight_decay: float = 0.01
    betas: tuple[float, ...] = (0.9, 0.95)
    grad_clip: float = 1.0
    # "per_group": clip the shared model (backbone and FINE's token initialisers) and FINE's
    # training-only heads (SGAD, P_imp) separately, each to grad_clip, so the heads' large
    # gradients never shrink the action's; "global": one norm over everything
    grad_clip_mode: str = "per_group"
    # every N steps: the gradient norm of each weighted loss term into the shared backbone
    # (logged as gn_action, gn_exp, gn_imp; sets FINE's aux gradient scale, fine.aux_grad_ratio)
    grad_norm_every: int = 50
    seed: int = 0
    precision: str = "auto"  # auto = bf16 autocast on a GPU that supports it, else fp32
    device: str = "auto"
    # how torchrun ranks share the model: "ddp" = every rank holds the whole model and optimizer,
    # gradients are all-reduced; "fsdp" = torch FSDP2 (fully_shard): parameters, gradients and
    # optimizer state are sharded over the ranks (each decoder layer of the language model is one
    # unit, then the rest), with sharded checkpoints (torch.distributed.checkpoint) and the full
    # weights written at the end. For models that do not fit one device (full 7B fine-tuning).
    strategy: str = "ddp"
    log_every: int = 10
    ckpt_every: int = 200
    eval_every: int = 0  # 0 = only at the end (when a validation split is configured)
    eval_batches: int = 16
    keep_checkpoints: int = 2
    # update counts whose checkpoints are written (beside every ckpt_every) and never rotated
    # away: the points of a convergence curve (finevln diagnose --convergence, docs/diagnosis.md)
    keep_steps: tuple[int, ...] = ()
    progress: bool = True

    def __post_init__(self) -> None:
        def bad(name: str, msg: str) -> None:
            raise ConfigError(f"train.{name}: {msg}")

        if self.steps < 0:
            bad("steps", f"must be >= 0 (0 = use epochs), got {self.steps}")
        if self.steps == 0 and not self.epochs > 0:
            bad("epochs", f"must be > 0 when train.steps=0, got {self.epochs}")
        if self.batch_size < 1:
            bad("batch_size", f"must be >= 1, got {self.batch_size}")
        for name in ("lr_lm", "lr_fine"):
            if not getattr(self, name) > 0:
                bad(name, f"must be > 0, got {getattr(self, name)}")
        if self.lr_projector < 0:
            bad("lr_projector", f"must be >= 0 (0 = lr_lm), got {self.lr_projector}")
        if self.lr_head < 0:
            bad("lr_head", f"must be >= 0 (0 = lr_lm), got {self.lr_head}")
        if self.lr_vision < 0:
            bad("lr_vision", f"must be >= 0 (0 = the vision encoder stays frozen), got {self.lr_vision}")
        if self.warmup_steps < 0:
            bad("warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            bad("min_lr_ratio", f"must be in [0, 1], got {self.min_lr_ratio}")
        if self.weight_decay < 0:
            bad("weight_decay", f"must be >= 0, got {self.weight_decay}")
        if self.grad_clip < 0:
            bad("grad_clip", f"must be >= 0 (0 = no clipping), got {self.grad_clip}")
        if self.grad_clip_mode not in ("per_group", "global"):
            bad("grad_clip_mode", f"{self.grad_clip_mode!r} is not one of ['per_group', 'global']")
        if self.grad_norm_every < 0:
            bad("grad_norm_every", f"must be >= 0 (0 = never measure), got {self.grad_norm_every}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            bad("betas", f"must be two numbers in [0, 1), got {list(self.betas)}")
        if self.precision not in PRECISIONS:
            bad("precision", f"{self.precision!r} is not one of {list(PRECISIONS)}")
        if self.device not in DEVICES:
            bad("device", f"{self.device!r} is not one of {list(DEVICES)}")
        if self.strategy not in STRATEGIES:
            bad("strategy", f"{self.strategy!r} is not one of {list(STRATEGIES)}")
        for name in ("log_every", "ckpt_every", "eval_batches", "keep_checkpoints"):
            if getattr(self, name) < 1:
                bad(name, f"must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0:
            bad("eval_every", f"must be >= 0, got {self.eval_every}")
        if any(isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in self.keep_steps):
            bad("keep_steps", f"must be update counts >= 1, got {list(self.keep_steps)}")


@dataclass(frozen=True)
class SyntheticDataConfig:
    """A synthetic task for trainer tests and benchmarks, not a stand-in for the benchmark:
    random frozen features per frame, and expert actions that are a fixed random linear
    function of the current frame's mean feature (so a policy can learn them)."""

    num_episodes: int = 16
    episode_length: int = 20  # frames per episode (T + 1), the last action is STOP
    feature_dim: int = 32
    grid: int = 4
    instruction_tokens: int = 12
    text_dim: int = 384
    geometric_dim: int = 4
    counterfactuals: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name != "seed" and getattr(self, f.name) < (0 if f.name == "counterfactuals" else 1):
                raise ValueError(f"data.synthetic.{f.name} must be positive, got {getattr(self, f.name)}")
        if self.episode_length < 2:
            raise ValueError("data.synthetic.episode_length must be >= 2")


@dataclass(frozen=True)
class DataConfig:
    source: str = "demonstrations"  # a key of finevln.train.sources.DATA_SOURCES
    root: str = "data/embedded"  # demonstrations directory (VLN-CE episodes + LeRobot trajectories)
    split: str = "train"
    val_split: str = "val_seen"  # "" = no validation loss
    budget: str = "D100"  # D30 / D70 / D100 from budgets_<split>.json next to the data; "" = all
    store: str = ""  # prepared store directory (source "store"); "" = <root>/prepared
    vision_tower: str = ""  # pretrained tower directory; "" = <root>/vision_tower
    landmarks: str = "gt"  # landmark phrases for the in-memory source: the episode's ground truth
    future_offset: int = 10  # k of t+ = min(t + k, T)
    max_episodes: int = 0  # 0 = all (a cap for quick runs and tests)
    # FINE's targets from a prepared store: "cached" = the teacher features prepare stored;
    # "online" = the frozen teachers run on each batch's future frames inside the data pipeline
    # (OnlineTargetProvider), for data sets too large to cache teacher features (R2R-CE at 518 px)
    targets: str = "cached"
    # what the policy reads as its instruction, at training and test time: "original" (the
    # episode's text) or "goal_code" ("Go to the <goal landmark>.", finevln.datasets.instructions):
    # the control that takes language grounding out (docs/diagnosis.md)
    instruction: str = "original"
    synthetic: SyntheticDataConfig = field(default_factory=SyntheticDataConfig)

    def __post_init__(self) -> None:
        if self.source not in DATA_SOURCES:
            raise ConfigError(f"data.source={self.source!r} is unknown; known data sources: {', '.join(DATA_SOURCES)}")
        if self.targets not in ("cached", "online"):
            raise ConfigError(f"data.targets={self.targets!r} is not one of ['cached', 'online']")
        if self.targets == "online" and self.source != "store":
            raise ConfigError("data.targets=online reads future frames through a prepared store: set data.source=store")
        if self.future_offset < 1 or self.max_episodes < 0:
            raise ConfigError("data.future_offset must be >= 1 and data.max_episodes >= 0")
        from finevln.datasets.instructions import INSTRUCTION_MODES

        if self.instruction not in INSTRUCTION_MODES:
            raise ConfigError(f"data.instruction={self.instruction!r} is not one of {list(INSTRUCTION_MODES)}")
        if self.instruction != "original" and self.source == "synthetic":
            raise ConfigError("data.instruction=goal_code names the goal landmark of a benchmark episode; "
                              "data.source=synthetic has none")
        if self.landmarks != "gt":
            raise ConfigError(f"data.landmarks={self.landmarks!r}: the in-memory source supports 'gt'; parsed "
                              "landmarks come from a prepared store (data.source=store)")

    def tower_dir(self) -> Path:
        return Path(self.vision_tower) if self.vision_tower else Path(self.root) / "vision_tower"

    def store_dir(self) -> Path:
        return Path(self.store) if self.store else Path(self.root) / "prepared"


@dataclass(frozen=True)
class ExperimentConfig:
    name: str = "experiment"
    output_dir: str = ""  # "" = runs/<name>
    data: DataConfig = field(default_factory=DataConfig)
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    fine: FineConfig = field(default_factory=FineConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    env: EnvSection = field(default_factory=EnvSection)  # where the run is evaluated (finevln eval's default --env)
    # the embedded backbones' grounding pretraining and co-training (finevln.qa_pretraining): no demonstrations
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    # DAgger with the embedded simulator's expert (finevln.train.dagger; rounds = 0: none)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)

    def __post_init__(self) -> None:
        if self.data.instruction == "goal_code" and self.fine.enabled:
            raise ConfigError("data.instruction=goal_code is a control of the baseline (fine.enabled=false): FINE's "
                              "landmark slots would still be parsed from the original instruction")
        if not self.name or "/" in self.name:
            raise ConfigError(f"name must be a non-empty string without '/', got {self.name!r}")
        if self.backbone.name not in BACKBONES:
            raise ConfigError(f"backbone.name={self.backbone.name!r} is unknown; known backbones: "
                              f"{', '.join(sorted(BACKBONES))}")
        if self.grounding.used:
            from finevln.qa_pretraining.pretrain import check_backbone

            check_backbone(self.backbone)
            if self.grounding.cotrain_weight > 0 and self.train.strategy == "fsdp":
                raise ConfigError("grounding.cotrain_weight > 0 runs the backbone's VLM outside the sharded forward; "
                                  "use train.strategy=ddp (the embedded backbones fit one device)")
            if self.data.source == "synthetic":
                raise ConfigError("grounding.pretrain / grounding.cotrain_weight ask questions about the benchmark's "
                                  "houses; data.source=synthetic has none (set data.source=store or demonstrations)")
        if self.dagger.enabled:
            if self.data.source != "store":
                raise ConfigError(f"dagger.rounds={self.dagger.rounds}: DAgger prepares every round's rollouts into a "
                                  f"store beside the demonstrations' and trains on them together; data.source="
                                  f"{self.data.source} has no store (set data.source=store)")
            if self.train.strategy == "fsdp":
                raise ConfigError("dagger.rounds > 0 continues each round from the last one's optimiser state; use "
                                  "train.strategy=ddp (the embedded policies fit one device)")

    def run_dir(self) -> Path:
        return Path(self.output_dir) if self.output_dir else Path("runs") / self.name

    @property
    def chunk(self) -> int:
        """C of the batch: the backbone's action chunk (the discrete head's or the trajectory head's)."""
        return BACKBONES[self.backbone.name].action_chunk(self.backbone)


def load_experiment(path: str | Path | None = None, overrides: list[str] | None = None,
                    data: dict[str, Any] | None = None) -> ExperimentConfig:
    """YAML (with ``base:``) + ``section.field=value`` overrides -> a validated config."""
    raw = load_yaml(path) if path is not None else dict(data or {})
    if path is not None and "name" not in raw:
        raw["name"] = Path(path).stem
    raw = apply_overrides(raw, list(overrides or []))
    return from_dict(ExperimentConfig, raw)


# Fields that name a file or directory. A run records them absolute (``with_absolute_paths``),
# so its folder's config works from any directory; "" keeps its meaning (derived from another
# field, or none).
PATH_FIELDS = ("output_dir", "data.root", "data.store", "data.vision_tower", "grounding.checkpoint",
               "backbone.qwen.model_dir", "backbone.navila.model_dir")


def with_absolute_paths(cfg: ExperimentConfig) -> ExperimentConfig:
    """``cfg`` with every ``PATH_FIELDS`` value absolute against the current directory (``~``
    expanded, ``..`` folded, symbolic links kept), as ``train`` records it in the run folder."""
    from dataclasses import replace

    def absolute(section: Any, dotted: str) -> Any:
        name, _, rest = dotted.partition(".")
        value = getattr(section, name)
        if rest:
            return replace(section, **{name: absolute(value, rest)})
        return replace(section, **{name: os.path.abspath(os.path.expanduser(value)) if value else value})

    for dotted in PATH_FIELDS:
        cfg = absolute(cfg, dotted)
    return cfg


# Fields that may differ between a checkpoint's config and the resuming run: they change
# logging, not the optimisation trajectory.
# The dagger section too: a round's training is fixed by its data, which the round's round.json
# and its store check (so a run may also be extended by more rounds).
RESUME_MAY_DIFFER = ("dagger.rounds", "dagger.beta", "dagger.updates_per_round", "dagger.learner",
                     "dagger.max_steps_factor", "grounding.ckpt_every", "train.log_every", "train.ckpt_every", "train.eval_every", "train.eval_batches",
                     "train.keep_checkpoints", "train.keep_steps", "train.progress", "output_dir")


def config_differences(saved: dict[str, Any], current: ExperimentConfig) -> list[str]:
    """Dotted fields whose values differ (ignoring ``RESUME_MAY_DIFFER``). A field the saved
    config lacks (added to finevln after the checkpoint) counts at its default: a checkpoint
    of an older version resumes unless a value it was trained with changed. Paths compare
    absolute (``with_absolute_paths``), as a run records them."""
    try:  # a run from before absolute paths recorded them relative to where it was started: here
        saved = to_dict(with_absolute_paths(from_dict(ExperimentConfig, saved)))
    except (ConfigError, TypeError, ValueError):  # a field it has is gone now: compare as saved
        pass
    return dict_differences(saved, to_dict(with_absolute_paths(current)), RESUME_MAY_DIFFER)
