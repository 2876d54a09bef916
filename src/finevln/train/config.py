"""The experiment config: one YAML file (``experiments/*.yaml``, ``base:`` composes files) plus
dotted overrides, resolved into frozen dataclasses: data, backbone, fine, train."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from finevln.backbones import BACKBONES
from finevln.backbones.config import BackboneConfig
from finevln.core.config import (ConfigError, Fraction, Hint, NonNegInt, OneOf, PosFloat, PosInt, Range, Rule,
                                 apply_overrides, dict_differences, from_dict, load_yaml, to_dict)
from finevln.datasets.instructions import INSTRUCTION_MODES
from finevln.envs import EnvSection
from finevln.fine.config import FineConfig
from finevln.qa_pretraining.config import EMBEDDED_BACKBONES, GroundingConfig
from finevln.train.dagger.config import DaggerConfig
from finevln.train.sources import DATA_SOURCES

# The version of the experiment config's layout and run keys: raised whenever fields are renamed
# or removed, so that a run directory of another layout is refused instead of misread (schema 1:
# the layout before fine.method and the removal of unused fields; its runs had no ``schema``).
CONFIG_SCHEMA = 2


@dataclass(frozen=True)
class TrainConfig:
    steps: Annotated[int, Range(ge=0, hint="0 = use epochs")] = 0  # optimisation steps; 0 = derive from epochs (the paper fixes epochs per budget)
    epochs: float = 2.0
    batch_size: PosInt = 32  # global batch: split evenly over torchrun ranks
    lr_lm: PosFloat = 5e-4  # language model, projector, embeddings, action head
    # the backbone's vision encoder (its "vision" parameter group); 0 = frozen. The embedded policies
    # read f_enc features computed once per frame and have no such group (paper: 5e-6 for Qwen2.5-VL)
    lr_vision: Annotated[float, Range(ge=0, hint="0 = the vision encoder stays frozen")] = 0.0
    lr_fine: PosFloat = 5e-4  # FINE's modules and the head's FINE readout
    # the backbone's "projector" group where it has one (NaVILA's mm_projector); 0 = lr_lm
    lr_projector: Annotated[float, Range(ge=0, hint="0 = lr_lm")] = 0.0
    warmup_steps: NonNegInt = 50  # linear warm-up, then cosine decay to min_lr_ratio * peak
    min_lr_ratio: Fraction = 0.1
    weight_decay: Annotated[float, Range(ge=0)] = 0.01
    betas: tuple[Annotated[float, Range(ge=0, lt=1)], Annotated[float, Range(ge=0, lt=1)]] = (0.9, 0.95)
    grad_clip: Annotated[float, Range(ge=0, hint="0 = no clipping")] = 1.0
    # "per_group": clip the shared model (backbone and FINE's token initialisers) and FINE's
    # training-only heads (SGAD, P_imp) separately, each to grad_clip, so the heads' large
    # gradients never shrink the action's; "global": one norm over everything
    grad_clip_mode: Literal["per_group", "global"] = "per_group"
    # every N steps: the gradient norm of each weighted loss term into the shared backbone
    # (logged as gn_action, gn_exp, gn_imp; sets FINE's aux gradient scale, fine.aux_grad_ratio)
    grad_norm_every: Annotated[int, Range(ge=0, hint="0 = never measure")] = 50
    seed: int = 0
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto = bf16 autocast on a GPU that supports it, else fp32
    device: Literal["auto", "cpu", "cuda"] = "auto"
    # how torchrun ranks share the model: "ddp" = every rank holds the whole model and optimizer,
    # gradients are all-reduced; "fsdp" = torch FSDP2 (fully_shard): parameters, gradients and
    # optimizer state are sharded over the ranks (each decoder layer of the language model is one
    # unit, then the rest), with sharded checkpoints (torch.distributed.checkpoint) and the full
    # weights written at the end. For models that do not fit one device (full 7B fine-tuning).
    strategy: Literal["ddp", "fsdp"] = "ddp"
    log_every: PosInt = 10
    ckpt_every: PosInt = 200
    eval_every: Annotated[int, Range(ge=0, hint="0 = only at the end")] = 0  # (when a validation split is configured)
    eval_batches: PosInt = 16
    keep_checkpoints: PosInt = 2
    # update counts whose checkpoints are written (beside every ckpt_every) and never rotated
    # away: the points of a convergence curve (finevln diagnose --convergence, docs/diagnosis.md)
    keep_steps: tuple[PosInt, ...] = ()
    progress: bool = True

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("epochs", lambda t: t.steps > 0 or t.epochs > 0, "must be > 0 when train.steps=0, got {epochs}"),
    )


@dataclass(frozen=True)
class SyntheticDataConfig:
    """A synthetic task for trainer tests and benchmarks, not a stand-in for the benchmark:
    random frozen features per frame, and expert actions that are a fixed random linear
    function of the current frame's mean feature (so a policy can learn them)."""

    num_episodes: PosInt = 16
    episode_length: Annotated[int, Range(ge=2)] = 20  # frames per episode (T + 1), the last action is STOP
    feature_dim: PosInt = 32
    grid: PosInt = 4
    instruction_tokens: PosInt = 12
    text_dim: PosInt = 384
    geometric_dim: PosInt = 4
    counterfactuals: NonNegInt = 2
    seed: int = 0


@dataclass(frozen=True)
class DataConfig:
    source: Annotated[str, OneOf(DATA_SOURCES, "data sources")] = "demonstrations"  # a key of finevln.train.sources.DATA_SOURCES
    root: str = "data/embedded"  # demonstrations directory (VLN-CE episodes + LeRobot trajectories)
    split: str = "train"
    val_split: str = "val_seen"  # "" = no validation loss
    budget: str = "D100"  # D30 / D70 / D100 from budgets_<split>.json next to the data; "" = all
    store: str = ""  # prepared store directory (source "store"); "" = <root>/prepared
    vision_tower: str = ""  # pretrained tower directory; "" = <root>/vision_tower
    # landmark phrases for the in-memory source: the episode's ground truth
    landmarks: Annotated[Literal["gt"], Hint("parsed landmarks come from a prepared store: data.source=store")] = "gt"
    future_offset: PosInt = 10  # k of t+ = min(t + k, T)
    max_episodes: Annotated[int, Range(ge=0, hint="0 = all")] = 0  # a cap for quick runs and tests
    # FINE's targets from a prepared store: "cached" = the teacher features prepare stored;
    # "online" = the frozen teachers run on each batch's future frames inside the data pipeline
    # (OnlineTargetProvider), for data sets too large to cache teacher features (R2R-CE at 518 px)
    targets: Literal["cached", "online"] = "cached"
    # what the policy reads as its instruction, at training and test time: "original" (the
    # episode's text) or "goal_code" ("Go to the <goal landmark>.", finevln.datasets.instructions):
    # the control that takes language grounding out (docs/diagnosis.md)
    instruction: Annotated[str, OneOf(INSTRUCTION_MODES, "instruction modes")] = "original"
    synthetic: SyntheticDataConfig = field(default_factory=SyntheticDataConfig)

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("targets", lambda d: d.targets != "online" or d.source == "store",
             "online reads future frames through a prepared store: set data.source=store"),
        Rule("instruction", lambda d: d.instruction == "original" or d.source != "synthetic",
             "goal_code names the goal landmark of a benchmark episode; data.source=synthetic has none"),
    )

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
    schema: Literal[2] = CONFIG_SCHEMA  # the config layout (CONFIG_SCHEMA), recorded with every run

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("data.instruction", lambda c: c.data.instruction != "goal_code" or c.fine.method == "baseline",
             "goal_code is a control of the baseline (fine.method=baseline): FINE's landmark slots would still be "
             "parsed from the original instruction"),
        Rule("name", lambda c: bool(c.name) and "/" not in c.name, "must be a non-empty string without '/', got {name!r}"),
        Rule("grounding.pretrain", lambda c: not c.grounding.used or c.backbone.name in EMBEDDED_BACKBONES,
             lambda c: f"(or grounding.cotrain_weight): the {c.backbone.name} backbone is not an embedded one "
                       f"({', '.join(EMBEDDED_BACKBONES)}); a real VLM comes pretrained, set grounding.pretrain=false "
                       "and grounding.cotrain_weight=0"),
        Rule("grounding.cotrain_weight", lambda c: not c.grounding.cotrain_weight > 0 or c.train.strategy != "fsdp",
             "> 0 runs the backbone's VLM outside the sharded forward; use train.strategy=ddp (the embedded "
             "backbones fit one device)"),
        Rule("data.source", lambda c: not c.grounding.used or c.data.source != "synthetic",
             "synthetic has none of the benchmark's houses that grounding.pretrain / grounding.cotrain_weight ask "
             "questions about (set data.source=store or demonstrations)"),
        Rule("data.source", lambda c: not c.dagger.enabled or c.data.source == "store",
             lambda c: f"{c.data.source} has no store, and dagger.rounds={c.dagger.rounds} prepares every round's "
                       "rollouts into a store beside the demonstrations' to train on them together (set data.source=store)"),
        Rule("dagger.rounds", lambda c: not c.dagger.enabled or c.train.strategy != "fsdp",
             "> 0 continues each round from the last one's optimiser state; use train.strategy=ddp (the embedded "
             "policies fit one device)"),
    )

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


def check_schema(saved: Any, where: str | Path) -> dict[str, Any]:
    """``saved`` (the config a run, a checkpoint or an export recorded) if it has this finevln's
    ``CONFIG_SCHEMA``; else a ``ConfigError`` naming ``where`` and the re-key. A config of schema
    1 (no ``schema`` field) names fields that are gone and was keyed by the old scheme: it is
    never read as a config of today."""
    schema = saved.get("schema", 1) if isinstance(saved, dict) else None
    if schema == CONFIG_SCHEMA:
        return saved
    if isinstance(schema, int) and schema < CONFIG_SCHEMA:
        raise ConfigError(f"{where}: made before the config re-key (schema {schema}, this finevln reads schema "
                          f"{CONFIG_SCHEMA}); retrain it, or regenerate the committed tables from their episodes "
                          "with `finevln report results/<table>`")
    raise ConfigError(f"{where}: config schema {schema!r} is not this finevln's ({CONFIG_SCHEMA}); use the finevln "
                      "that made it")


def load_saved_experiment(path: str | Path) -> ExperimentConfig:
    """The experiment config recorded in ``path`` (a run's or an export's ``config.json``), refused
    with one line naming its folder when it is of another ``CONFIG_SCHEMA`` (``check_schema``)."""
    from finevln.core.io import read_json

    path = Path(path)
    return from_dict(ExperimentConfig, check_schema(read_json(path), path.parent))


def config_differences(saved: dict[str, Any], current: ExperimentConfig) -> list[str]:
    """Dotted fields whose values differ (ignoring ``RESUME_MAY_DIFFER``); ``saved`` is of this
    ``CONFIG_SCHEMA`` (``check_schema``). A field the saved config lacks counts at its default.
    Paths compare absolute (``with_absolute_paths``), as a run records them."""
    try:  # a run recorded its paths relative to where it was started: here
        saved = to_dict(with_absolute_paths(from_dict(ExperimentConfig, saved)))
    except (ConfigError, TypeError, ValueError):  # a value refused now: compare as saved
        pass
    return dict_differences(saved, to_dict(with_absolute_paths(current)), RESUME_MAY_DIFFER)
