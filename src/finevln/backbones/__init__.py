"""The ``Backbone`` protocol and the embedded policies that satisfy it.

``BACKBONES`` is the one table of backbones (name -> class); ``build_policy`` composes a
backbone with FINE (or without it) from the configs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from finevln.backbones.base import Backbone, Context, Processor
from finevln.backbones.small_vlm.processor import SmallVLMProcessor
from finevln.backbones.continuous.modeling import ContinuousPolicy
from finevln.backbones.discrete.modeling import DiscretePolicy
from finevln.backbones.navila.modeling import NavilaTextActionPolicy
from finevln.backbones.navila.processor import NavilaProcessor
from finevln.backbones.policy import FinePolicy, PolicyOutput
from finevln.backbones.qwen2_5_vl.modeling import QwenDualVLNPolicy, QwenTextActionPolicy
from finevln.backbones.qwen2_5_vl.processor import QwenVLProcessor

if TYPE_CHECKING:
    from finevln.backbones.config import BackboneConfig

# Processors by name (episode + observation -> a backbone's inputs); a prepared store records
# which one made its instruction ids and frame features (prepare.processor), and training refuses a
# store of another processor than its backbone's. ``finevln prepare`` builds each through its
# ``from_prepare(config, load_tower=...)``.
PROCESSORS: dict[str, type] = {
    "embedded": SmallVLMProcessor,  # MiniLM WordPiece ids + f_enc features (both embedded policies)
    # the model directory's tokenizer + its own frozen vision encoder's patch features (prepare.qwen)
    "qwen2_5_vl": QwenVLProcessor,
    # the checkpoint's Llama-3 tokenizer + its own frozen SigLIP layers' patch features (prepare.navila)
    "navila": NavilaProcessor,
}

BACKBONES: dict[str, type] = {
    "discrete": DiscretePolicy,  # NaVILA class: STOP / FORWARD / LEFT / RIGHT
    "continuous": ContinuousPolicy,  # InternVLA-N1 DualVLN class: flow-matching waypoints
    # Qwen2.5-VL through transformers (weights from backbone.qwen.model_dir; docs/qwen2_5_vl.md)
    "qwen2_5_vl_dualvln": QwenDualVLNPolicy,  # InternVLA-N1: latent queries -> flow-matching System 1
    "qwen2_5_vl_text": QwenTextActionPolicy,  # NaVILA: "The next action is move forward 75 cm"
    # NaVILA itself: a VILA checkpoint (SigLIP + mlp_downsample + Llama-3-8B; backbone.navila.model_dir;
    # docs/backbones_navila.md), its prompt and the same text actions
    "navila": NavilaTextActionPolicy,
}


def build_backbone(cfg: "BackboneConfig", feature_dim: int, grid_hw: tuple[int, int]):
    if cfg.name not in BACKBONES:
        raise ValueError(f"unknown backbone {cfg.name!r}; known backbones: {', '.join(sorted(BACKBONES))}")
    return BACKBONES[cfg.name](cfg, feature_dim, tuple(grid_hw))


def build_policy(cfg: "BackboneConfig", fine_cfg, *, feature_dim: int, grid_hw: tuple[int, int],
                 text_dim: int, semantic_dim: int, geometric_dim: int) -> FinePolicy:
    """Backbone first, then FINE: the backbone's initial weights are the same with FINE on or off
    at the same seed (FINE only appends parameters)."""
    backbone = build_backbone(cfg, feature_dim, grid_hw)
    fine = None
    if fine_cfg is not None and fine_cfg.num_tokens > 0:
        from finevln.fine import FineModule

        fine = FineModule(fine_cfg, hidden_size=backbone.hidden_size, text_dim=text_dim, feature_dim=feature_dim,
                          semantic_dim=semantic_dim, geometric_dim=geometric_dim, grid_hw=tuple(grid_hw))
    return FinePolicy(backbone, fine)


__all__ = ["BACKBONES", "PROCESSORS", "Backbone", "Context", "SmallVLMProcessor", "Processor", "ContinuousPolicy", "DiscretePolicy", "FinePolicy", "NavilaProcessor", "NavilaTextActionPolicy",
           "PolicyOutput", "QwenDualVLNPolicy", "QwenTextActionPolicy", "QwenVLProcessor", "build_backbone", "build_policy"]
