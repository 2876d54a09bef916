"""The ``backbone:`` section of an experiment config: which backbone (a key of
``finevln.backbones.BACKBONES``; the experiment config checks the name against the table) and
each backbone's own sub-config, kept next to its code."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, ClassVar

from finevln.backbones.continuous.config import TrajectoryHeadConfig
from finevln.backbones.discrete.config import DiscreteHeadConfig
from finevln.backbones.small_vlm.config import VLMConfig
from finevln.backbones.navila.config import NavilaConfig
from finevln.backbones.qwen2_5_vl.config import QwenVLConfig
from finevln.core.config import OneOf, PosInt, Rule

__all__ = ["BackboneConfig", "DiscreteHeadConfig", "NavilaConfig", "QwenVLConfig", "TrajectoryHeadConfig", "VLMConfig"]


@dataclass(frozen=True)
class BackboneConfig:
    name: Annotated[str, OneOf("finevln.backbones:BACKBONES", "backbones")] = "discrete"  # a key of finevln.backbones.BACKBONES
    vlm: VLMConfig = field(default_factory=VLMConfig)
    discrete: DiscreteHeadConfig = field(default_factory=DiscreteHeadConfig)
    continuous: TrajectoryHeadConfig = field(default_factory=TrajectoryHeadConfig)
    # the Qwen2.5-VL backbones (qwen2_5_vl_dualvln reads backbone.continuous for its System 1;
    # both read backbone.vlm.history_frames and max_instruction_tokens)
    qwen: QwenVLConfig = field(default_factory=QwenVLConfig)
    # NaVILA's VILA checkpoint (reads backbone.vlm.history_frames and max_instruction_tokens)
    navila: NavilaConfig = field(default_factory=NavilaConfig)
    fine_readout_heads: PosInt = 4  # heads of the head's cross-attention over processed FINE tokens

    # a model directory's hidden size (Qwen2.5-VL, NaVILA) is checked when the model loads
    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("fine_readout_heads", lambda b: b.name.startswith("qwen2_5_vl") or b.name == "navila"
             or b.vlm.hidden_size % b.fine_readout_heads == 0,
             lambda b: f"{b.fine_readout_heads} must divide backbone.vlm.hidden_size={b.vlm.hidden_size}"),
    )
