"""Reading a local NaVILA / VILA checkpoint folder into transformers' own classes. Nothing is
downloaded.

The layout, from VILA's ``LlavaMetaModel.save_pretrained`` (``llava/model/llava_arch.py`` in
mateoguaman/NaVILA, the same in NVlabs/VILA) and ``get_model_config`` (``llava/model/utils.py``:
a dict ``*_cfg`` in the top-level config means the sub-folder of that name)::

    config.json          model_type "llava_llama"; hidden_size, mm_hidden_size,
                         mm_vision_select_layer (-2), mm_vision_select_feature (cls_patch), ...
    llm/                 LlamaForCausalLM.save_pretrained + the tokenizer (Llama-3-8B)
    vision_tower/        SiglipVisionModel.save_pretrained + SiglipImageProcessor (so400m/14-384)
    mm_projector/        MultimodalProjector.save_pretrained: config.json (model_type v2l_projector,
                         mm_projector_type mlp_downsample) + weights named layers.1 / .2 / .4

Every check names the file and what is wrong: a missing sub-folder or file, another model type
(top level, LM, vision tower or projector), or sizes that do not fit together.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from finevln.backbones.navila.projector import MlpDownsampleProjector
from finevln.backbones.weights import WEIGHT_FILES, read_tensors, state_identity, weight_files
TOP_MODEL_TYPES = ("llava_llama",)
# sub-folder -> (the model_type its config.json must have, what it is)
SUBFOLDERS = {"llm": ("llama", "the language model (LlamaForCausalLM)"),
              "vision_tower": ("siglip_vision_model", "the vision tower (SiglipVisionModel)"),
              "mm_projector": ("v2l_projector", "the projector (mlp_downsample)")}


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable ({e})") from None


def check_checkpoint_dir(model_dir: str | Path) -> Path:
    """The folder must hold config.json of a llava_llama model and the three sub-model folders,
    each with its config.json (of the expected model type) and weights; llm/ also the tokenizer."""
    if not model_dir:
        raise ValueError("backbone.navila.model_dir is empty: set it to a local NaVILA checkpoint folder "
                         "(VILA layout: config.json, llm/, vision_tower/, mm_projector/; nothing is downloaded)")
    path = Path(model_dir)
    if not path.is_dir():
        raise FileNotFoundError(f"backbone.navila.model_dir={str(path)!r} is not a directory")
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path}: missing config.json (expected a NaVILA / VILA checkpoint folder)")
    top = _read_json(path / "config.json")
    if top.get("model_type") not in TOP_MODEL_TYPES:
        raise ValueError(f"{path}/config.json: model_type={top.get('model_type')!r}, expected 'llava_llama' "
                         "(a NaVILA / VILA checkpoint with a Llama language model)")
    for sub, (model_type, what) in SUBFOLDERS.items():
        folder = path / sub
        if not folder.is_dir():
            raise FileNotFoundError(f"{path}: missing the sub-folder {sub}/ ({what})")
        if not (folder / "config.json").is_file():
            raise FileNotFoundError(f"{folder}: missing config.json ({what})")
        if not any((folder / n).is_file() for n in WEIGHT_FILES):
            raise FileNotFoundError(f"{folder}: missing model.safetensors (or model.safetensors.index.json and its "
                                    f"shards) ({what})")
        got = _read_json(folder / "config.json").get("model_type")
        if got != model_type:
            raise ValueError(f"{folder}/config.json: model_type={got!r}, expected {model_type!r} ({what})")
    if not any((path / "llm" / n).is_file() for n in ("tokenizer.json", "tokenizer_config.json")):
        raise FileNotFoundError(f"{path / 'llm'}: missing tokenizer.json (VILA saves the tokenizer with the LM)")
    return path


def checkpoint_configs(model_dir: str | Path) -> dict[str, Any]:
    """{"top": the top-level config (dict), "llm": LlamaConfig, "vision": SiglipVisionConfig,
    "projector": its config (dict)}, checked against each other: projector type mlp_downsample,
    vision features cls_patch (SigLIP has no CLS token: every patch), select layer inside the
    tower, mm_hidden_size = the tower's width, hidden_size = the LM's."""
    from transformers import LlamaConfig, SiglipVisionConfig

    path = check_checkpoint_dir(model_dir)
    top = _read_json(path / "config.json")
    llm = LlamaConfig.from_pretrained(str(path / "llm"), local_files_only=True)
    vision = SiglipVisionConfig.from_pretrained(str(path / "vision_tower"), local_files_only=True)
    projector = _read_json(path / "mm_projector" / "config.json")
    where = f"{path}/config.json"
    if projector.get("mm_projector_type") != "mlp_downsample":
        raise ValueError(f"{path}/mm_projector/config.json: mm_projector_type={projector.get('mm_projector_type')!r}, "
                         "expected 'mlp_downsample' (NaVILA's projector)")
    feature = top.get("mm_vision_select_feature", "patch")
    if feature != "cls_patch":
        raise ValueError(f"{where}: mm_vision_select_feature={feature!r}, expected 'cls_patch' (SigLIP has no CLS "
                         "token: NaVILA keeps every patch)")
    layer = int(top.get("mm_vision_select_layer", -2))
    n = int(vision.num_hidden_layers)
    if not -n <= layer < 0 and not 0 < layer <= n:
        raise ValueError(f"{where}: mm_vision_select_layer={layer} is outside the vision tower's {n} layers")
    for key, want, what in (("mm_hidden_size", vision.hidden_size, "the vision tower's width"),
                            ("hidden_size", llm.hidden_size, "the language model's width")):
        if key in top and top[key] is not None and int(top[key]) != int(want):
            raise ValueError(f"{where}: {key}={top[key]}, but {what} is {want} (sub-folders of another size?)")
    return {"top": top, "llm": llm, "vision": vision, "projector": projector}


def select_layer_depth(configs: dict[str, Any]) -> int:
    """How many encoder layers the selected hidden state has passed (hidden_states[select_layer]:
    -2 of 27 layers = after 26 layers)."""
    layer = int(configs["top"].get("mm_vision_select_layer", -2))
    n = int(configs["vision"].num_hidden_layers)
    return n + 1 + layer if layer < 0 else layer


def load_state(folder: Path) -> dict[str, torch.Tensor]:
    """Every tensor of a sub-model folder's safetensors weights (one file or an index and its shards)."""
    return read_tensors(weight_files(folder))


def _strict_load(module: nn.Module, state: dict[str, torch.Tensor], where: Path) -> None:
    """``load_state_dict(strict=True)`` with torch's long message cut to its first problem."""
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        first = next((ln for ln in lines if "size mismatch" in ln), lines[-1] if lines else str(e))
        raise ValueError(f"{where}: does not fit the model its config.json describes ({first})") from None


def load_projector(model_dir: str | Path, configs: dict[str, Any] | None = None) -> MlpDownsampleProjector:
    """Our ``MlpDownsampleProjector`` with ``mm_projector/``'s weights, strict (same names and shapes)."""
    path = Path(model_dir)
    configs = configs or checkpoint_configs(path)
    projector = MlpDownsampleProjector(int(configs["vision"].hidden_size), int(configs["llm"].hidden_size))
    _strict_load(projector, load_state(path / "mm_projector"), path / "mm_projector" / "model.safetensors")
    return projector


def load_llm(model_dir: str | Path, attn_implementation: str = "sdpa", dtype: str = "float32") -> nn.Module:
    """transformers' ``LlamaForCausalLM`` from ``llm/``."""
    from transformers import LlamaForCausalLM

    path = Path(model_dir)
    if attn_implementation.startswith("flash") and importlib.util.find_spec("flash_attn") is None:
        raise ImportError("backbone.navila.attn_implementation=flash_attention_2 needs the flash-attn package")
    try:
        return LlamaForCausalLM.from_pretrained(str(path / "llm"), local_files_only=True, dtype=getattr(torch, dtype),
                                                attn_implementation=attn_implementation)
    except RuntimeError as e:  # transformers reports mismatched shapes as one RuntimeError
        first = next((ln.strip() for ln in str(e).splitlines() if "size mismatch" in ln or "shape" in ln),
                     str(e).splitlines()[0])
        raise ValueError(f"{path / 'llm'}: does not fit its config.json ({first})") from None


VISION_PREFIX = "vision_model."  # SigLIP's weight names before transformers 5 (VILA's checkpoints)


def _siglip(model_dir: str | Path) -> tuple[Any, Path]:
    """``SiglipVisionModel`` with ``vision_tower/``'s weights, strict; the weight names of either
    transformers layout (``vision_model.embeddings...`` as VILA saved them, or ``embeddings...``)."""
    from transformers import SiglipVisionConfig, SiglipVisionModel

    path = Path(model_dir) / "vision_tower"
    cfg = SiglipVisionConfig.from_pretrained(str(path), local_files_only=True)
    tower = SiglipVisionModel._from_config(cfg)
    state = load_state(path)
    inner = "vision_model" in dict(tower.named_children())
    renamed = {}
    for k, v in state.items():
        bare = k[len(VISION_PREFIX):] if k.startswith(VISION_PREFIX) else k
        renamed[VISION_PREFIX + bare if inner else bare] = v
    _strict_load(tower, renamed, path / "model.safetensors")
    return tower, path


def vision_body(tower: Any) -> Any:
    """The module holding ``embeddings`` and ``encoder`` (``vision_model`` before transformers 5)."""
    return getattr(tower, "vision_model", tower)


def load_vision_tower(model_dir: str | Path, depth: int, *, with_identity: bool = False) -> Any:
    """The SigLIP embeddings and its first ``depth`` encoder layers from ``vision_tower/``, float32,
    frozen, strict (a weight of the wrong shape is refused, naming the folder). With
    ``with_identity``: ``(tower, SHA-256 of the tensors it uses)``."""
    tower, _ = _siglip(model_dir)
    body = vision_body(tower)
    body.encoder.layers = body.encoder.layers[:depth]
    state = {k: v for k, v in body.state_dict().items() if k.startswith(("embeddings.", "encoder."))}
    tower = tower.float().eval().requires_grad_(False)
    return (tower, state_identity(state)) if with_identity else tower


def vision_layers(model_dir: str | Path, first: int, last: int) -> nn.ModuleList:
    """SigLIP encoder layers ``first .. last - 1`` of ``vision_tower/`` (the tuned top of f_enc's path)."""
    tower, _ = _siglip(model_dir)
    return nn.ModuleList(list(vision_body(tower).encoder.layers)[first:last])


@torch.no_grad()
def siglip_hidden_state(tower: Any, pixels: torch.Tensor, depth: int | None = None) -> torch.Tensor:
    """The hidden state after ``depth`` encoder layers (all the tower has: None): the
    embeddings, then the layers, no post-layernorm (VILA's ``hidden_states[select_layer]``)."""
    vm = vision_body(tower)
    layers = vm.encoder.layers if depth is None else vm.encoder.layers[:depth]
    h = vm.embeddings(pixels.to(next(tower.parameters()).dtype))
    for layer in layers:
        h = layer(h, None)
    return h
