"""Tiny configs shared by the backbone tests."""

from finevln.backbones.config import BackboneConfig
from finevln.core.config import from_dict
from finevln.fine import FineConfig


def tiny_backbone(name: str = "discrete", lm: str = "llama", chunk: int = 1, **vlm) -> BackboneConfig:
    v = dict(lm=lm, hidden_size=32, num_layers=2, num_heads=4, history_frames=2, history_tokens=1,
             text_embedding="learned", vocab_size=2048, max_instruction_tokens=32)
    v.update(vlm)
    # through the loader, which checks a config as it checks a YAML file's
    return from_dict(BackboneConfig, {"name": name, "vlm": v, "discrete": {"chunk_size": chunk, "rebalance": "none"},
                                      "continuous": {"chunk": 4, "width": 32, "cond_dim": 32, "layers": 1}}, "backbone")


def tiny_fine(**kw) -> FineConfig:
    base = dict(num_slots=3, sgad_width=32, sgad_depth=1, contrastive_dim=16)
    base.update(kw)
    return from_dict(FineConfig, base, "fine")
