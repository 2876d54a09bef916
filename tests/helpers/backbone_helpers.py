"""Tiny configs shared by the backbone tests."""

from finevln.backbones.config import BackboneConfig, DiscreteHeadConfig, TrajectoryHeadConfig, VLMConfig
from finevln.fine import FineConfig


def tiny_backbone(name: str = "discrete", lm: str = "llama", chunk: int = 1, **vlm) -> BackboneConfig:
    v = dict(lm=lm, hidden_size=32, num_layers=2, num_heads=4, history_frames=2, history_tokens=1,
             text_embedding="learned", vocab_size=2048, max_instruction_tokens=32)
    v.update(vlm)
    return BackboneConfig(name=name, vlm=VLMConfig(**v), discrete=DiscreteHeadConfig(chunk_size=chunk, rebalance="none"),
                          continuous=TrajectoryHeadConfig(chunk=4, width=32, cond_dim=32, layers=1))


def tiny_fine(**kw) -> FineConfig:
    base = dict(num_slots=3, sgad_width=32, sgad_depth=1, contrastive_dim=16)
    base.update(kw)
    return FineConfig(**base)
