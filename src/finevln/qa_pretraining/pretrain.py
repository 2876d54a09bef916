"""``finevln pretrain-vlm``: pretrain an embedded backbone's small VLM on grounding questions.

The paper's backbones are pretrained VLMs that are then fine-tuned on demonstrations under a
budget ("Backbone pretraining is unchanged across budgets. Only the VLN fine-tuning set is
subsampled", Sec. Experimental Setup). This stage is that pretraining for the embedded
backbones: the whole small VLM (text projection, frame projector, type embeddings, head
queries, language model) and a temporary answer head learn the questions of
``finevln.qa_pretraining.questions`` about view pairs of the TRAINING houses. No demonstration is
read, so the checkpoint counts against no budget and is the same for every budget, method and
seed; baseline and FINE both start from it.

Cached under ``<data.root>/pretrained_vlm/<key>/`` (``vlm.safetensors``, ``answer_head.safetensors``,
``pretrained.json`` with the identity it was built for, the held-out accuracy table and the
size and SHA-256 of both weight files, checked wherever they are loaded); the key
covers the training houses, the vision tower, the VLM config, the head-query count, the
tokenizer and the pretraining fields of ``grounding:``. Resumable: an interrupted run continues
from ``partial.safetensors`` (model, optimiser, schedule; batches are a pure function of the
step; ``finevln.core.state``, nothing unpickled).
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator

import torch

from finevln.core.config import ConfigError, config_hash, dict_differences, to_dict
from finevln.core.errors import IntegrityError
from finevln.core.io import atomic_path, atomic_write_json, file_mismatch, read_json, sha256_file
from finevln.core.state import load_state, save_state
from finevln.qa_pretraining.bank import GroundingBank, bank_key, build_bank, load_bank, split_scenes
from finevln.qa_pretraining.config import EMBEDDED_BACKBONES, PRETRAIN_FIELDS, GroundingConfig
from finevln.qa_pretraining.model import AnswerHead, evaluate_qa, qa_step

if TYPE_CHECKING:
    from finevln.backbones.config import BackboneConfig

PRETRAIN_VERSION = 1
WEIGHTS, HEAD_WEIGHTS, META, PARTIAL = "vlm.safetensors", "answer_head.safetensors", "pretrained.json", "partial.safetensors"
HELD_OUT_SPLIT = "val_unseen"


def check_backbone(backbone_cfg: "BackboneConfig") -> None:
    if backbone_cfg.name not in EMBEDDED_BACKBONES:
        raise ConfigError(f"grounding.pretrain / grounding.cotrain_weight: the {backbone_cfg.name} backbone is not an "
                          f"embedded one ({', '.join(EMBEDDED_BACKBONES)}); a real VLM comes pretrained, set "
                          "grounding.pretrain=false and grounding.cotrain_weight=0")


def load_tower_with_hash(tower_dir: Path) -> tuple[Any, str]:
    """The frozen vision tower in ``tower_dir`` and the data hash it was pretrained on (its
    metadata's ``data_hash``), which a pretrained VLM's ``identity`` records."""
    from finevln.encoders.vision.tower import TOWER_META, load_vision_tower

    tower = load_vision_tower(tower_dir)
    return tower, str(read_json(tower_dir / TOWER_META).get("data_hash", "unknown"))


def build_vlm(backbone_cfg: "BackboneConfig", tower: Any) -> Any:
    """The (untrained) VLM of ``backbone_cfg``'s backbone, sized to ``tower``'s features and grid."""
    from finevln.backbones import build_backbone

    grid = int(tower.cfg.grid)
    return build_backbone(backbone_cfg, int(tower.feature_dim), (grid, grid)).vlm


def identity(backbone_cfg: "BackboneConfig", vlm: Any, tower_hash: str) -> dict[str, Any]:
    """What a pretrained checkpoint must match to be loaded into a policy."""
    from finevln.backbones.small_vlm.processor import SmallVLMProcessor

    return {"backbone.vlm": to_dict(backbone_cfg.vlm), "num_queries": int(vlm.num_queries),
            "feature_dim": int(vlm.feature_dim), "grid_hw": list(vlm.grid_hw),
            "tokenizer": SmallVLMProcessor.tokenizer_identity, "vision_tower": tower_hash}


def _pretrain_fields(g: GroundingConfig) -> dict[str, Any]:
    d = to_dict(g)
    return {k: d[k] for k in PRETRAIN_FIELDS}


def _bank_fields(g: GroundingConfig, split: str) -> dict[str, Any]:
    out = {"pairs": g.train_pairs if split == "train" else g.val_pairs, "seed": g.seed + (0 if split == "train" else 1),
           "question_types": list(g.question_types), "min_pixels": g.min_pixels, "history_prob": g.history_prob}
    if g.object_view_prob > 0 and split == "train":  # the held-out bank keeps random views: comparable accuracies
        out["object_view_prob"] = g.object_view_prob
    return out


def ensure_bank(data_root: Path, split: str, g: GroundingConfig, tower: Any, tower_hash: str, max_tokens: int,
                log: Callable[[str], None] = print, progress: bool = True) -> GroundingBank:
    """The cached question bank of ``split`` (built on first use, under a lock)."""
    from finevln.backbones.small_vlm.processor import SmallVLMProcessor
    from finevln.core.locks import output_lock

    processor = SmallVLMProcessor(max_tokens)
    fields = {**_bank_fields(g, split), "max_tokens": max_tokens}
    key = bank_key(data_root, split, fields, tower_hash, processor.tokenizer_identity)
    out = data_root / "grounding_bank" / f"{split}-{key}"
    with output_lock(out, f"grounding bank {split}", wait=True, log=log):
        try:
            bank = load_bank(out)
            log(f"grounding bank: reusing {out}")
            return bank
        except FileNotFoundError:
            pass
        except IntegrityError as e:
            log(f"grounding bank: rebuilding it; the cached one is not reused ({e})")
        return build_bank(data_root, split, n_pairs=fields["pairs"], seed=fields["seed"],
                          qtypes=tuple(g.question_types), min_pixels=g.min_pixels, history_prob=g.history_prob,
                          tower=tower, tokenize=processor.instruction_ids, out_dir=out, key_inputs=fields, log=log,
                          progress=progress, object_view_prob=fields.get("object_view_prob", 0.0))


def pretrained_dir(data_root: Path, backbone_cfg: "BackboneConfig", g: GroundingConfig, ident: dict[str, Any],
                   houses: list[str] | None = None) -> Path:
    """``<data_root>/pretrained_vlm/<key>``; ``houses``: the training houses' scene ids (default:
    those of the train split's episodes)."""
    from finevln.encoders.vision.views import scene_keys

    houses = split_scenes(data_root, "train") if houses is None else houses
    key = config_hash({"version": PRETRAIN_VERSION, "identity": ident, "grounding": _pretrain_fields(g),
                       "houses": scene_keys(data_root, houses)})
    return data_root / "pretrained_vlm" / key


def _lr(step: int, g: GroundingConfig) -> float:
    warm = min(g.warmup_steps, g.steps // 10)
    if step < warm:
        return (step + 1) / warm
    progress = min(1.0, (step - warm) / max(1, g.steps - warm))
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress))


def ensure_pretrained_vlm(data_root: str | Path, tower_dir: str | Path, backbone_cfg: "BackboneConfig",
                          g: GroundingConfig, *, log: Callable[[str], None] = print, progress: bool = True,
                          force: bool = False) -> Path:
    """The directory of the grounding-pretrained VLM for this backbone config: reused when
    cached, else pretrained (resuming an interrupted run) and written. Holds a lock, so two
    training jobs starting together build it once."""
    from finevln.core.locks import output_lock

    check_backbone(backbone_cfg)
    data_root, tower_dir = Path(data_root), Path(tower_dir)
    tower, tower_hash = load_tower_with_hash(tower_dir)
    torch.manual_seed(g.seed)
    vlm = build_vlm(backbone_cfg, tower)
    ident = identity(backbone_cfg, vlm, tower_hash)
    out = pretrained_dir(data_root, backbone_cfg, g, ident)
    with output_lock(out, "finevln pretrain-vlm", wait=True, log=log):
        if (out / META).is_file() and not force:
            problem = checkpoint_problem(out)
            if problem is None:
                log(f"pretrained VLM: reusing {out}")
                return out
            log(f"pretrained VLM: pretraining it again; the cached one is not reused ({problem})")
        from finevln.core.shipped import install_shipped

        if not force and install_shipped("pretrained_vlm", out.name, out, log=log):  # the embedded default's
            if checkpoint_problem(out) is None:
                return out
        _pretrain(data_root, out, vlm, tower, tower_hash, backbone_cfg, g, ident, log=log, progress=progress)
    return out


def _pretrain(data_root: Path, out: Path, vlm: Any, tower: Any, tower_hash: str, backbone_cfg: "BackboneConfig",
              g: GroundingConfig, ident: dict[str, Any], *, log: Callable[[str], None], progress: bool) -> None:
    from safetensors.torch import save_file
    from tqdm.auto import tqdm

    started = time.time()
    max_tokens = backbone_cfg.vlm.max_instruction_tokens
    history = backbone_cfg.vlm.history_frames
    bank = ensure_bank(data_root, "train", g, tower, tower_hash, max_tokens, log=log, progress=progress)
    held_out = None
    if g.val_pairs:
        try:
            held_out = ensure_bank(data_root, HELD_OUT_SPLIT, g, tower, tower_hash, max_tokens, log=log, progress=progress)
        except (FileNotFoundError, ValueError) as err:  # a data root without val_unseen houses: no held-out table
            log(f"pretrained VLM: no held-out accuracy ({err})")
    bank_seconds = time.time() - started
    head = AnswerHead(vlm.hidden_size)
    params = [p for p in list(vlm.parameters()) + list(head.parameters()) if p.requires_grad]
    groups = [{"params": [p for p in params if p.ndim >= 2], "weight_decay": g.weight_decay},
              {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]
    opt = torch.optim.AdamW(groups, lr=g.lr, betas=(0.9, 0.95))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr(s, g))
    start, curve = 0, []
    partial = out / PARTIAL
    (out / "partial.pt").unlink(missing_ok=True)  # older versions' pickled state: never loaded
    if partial.is_file():
        state = load_state(partial)
        vlm.load_state_dict(state["vlm"])
        head.load_state_dict(state["head"])
        opt.load_state_dict(state["opt"])
        sched.load_state_dict(state["sched"])
        start, curve = int(state["step"]), list(state["curve"])
        log(f"pretrained VLM: resuming at step {start} of {g.steps}")
    vlm.train()
    head.train()
    bar = tqdm(total=g.steps, initial=start, desc="pretrain VLM (grounding QA)", dynamic_ncols=True, disable=not progress)
    loss_sum = acc_sum = 0.0
    for step in range(start, g.steps):
        gen = torch.Generator().manual_seed(g.seed * 1_000_003 + step)  # the batch is a function of the step
        batch = bank.batch(torch.randint(len(bank), (g.batch_size,), generator=gen), history)
        loss, acc = qa_step(vlm, head, batch, opt, params)
        sched.step()
        loss_sum, acc_sum = loss_sum + loss, acc_sum + acc
        bar.update(1)
        if (step + 1) % 50 == 0 or step + 1 == g.steps:
            k = 50 if (step + 1) % 50 == 0 else (step + 1) % 50
            curve.append({"step": step + 1, "loss": loss_sum / k, "accuracy": acc_sum / k})
            bar.set_postfix(loss=f"{loss_sum / k:.3f}", acc=f"{acc_sum / k:.2f}")
            loss_sum = acc_sum = 0.0
        if (step + 1) % g.ckpt_every == 0 and step + 1 < g.steps:
            save_state(partial, {"vlm": vlm.state_dict(), "head": head.state_dict(), "opt": opt.state_dict(),
                                 "sched": sched.state_dict(), "step": step + 1, "curve": curve})
    bar.close()
    table = {}
    if held_out is not None:
        table = evaluate_qa(vlm, head, held_out, history, torch.device("cpu"))
    train_table = evaluate_qa(vlm, head, bank, history, torch.device("cpu"), limit=2000)
    files = {}
    for name, module in ((WEIGHTS, vlm), (HEAD_WEIGHTS, head)):
        with atomic_path(out / name) as tmp:
            save_file({k: v.contiguous() for k, v in module.state_dict().items()}, str(tmp))
            files[name] = {"bytes": tmp.stat().st_size, "sha256": sha256_file(tmp)}
    meta = {"files": files, "version": PRETRAIN_VERSION, "identity": ident, "grounding": _pretrain_fields(g),
            "backbone": backbone_cfg.name, "data_root": str(data_root), "train_bank": bank.meta,
            "held_out_bank": held_out.meta if held_out is not None else None, "held_out_split": HELD_OUT_SPLIT,
            "held_out_accuracy": table, "train_accuracy_first_2000": train_table, "curve": curve,
            "seconds": {"bank": bank_seconds, "total": time.time() - started}}
    atomic_write_json(out / META, meta)
    partial.unlink(missing_ok=True)
    log(f"pretrained VLM: written to {out} in {time.time() - started:.0f} s")
    for q, row in table.items():
        log(f"  held-out {q:9s} accuracy {row['accuracy']:.3f} (majority {row['majority']:.3f}, n={row['n']})")


def checkpoint_problem(path: Path) -> str | None:
    """Why the pretrained checkpoint in ``path`` cannot be used as it is (a weight file missing
    or differing from the size and SHA-256 in ``pretrained.json``), None if it can."""
    files = read_json(path / META).get("files", {})
    for name in (WEIGHTS, HEAD_WEIGHTS):
        problem = file_mismatch(path / name, files.get(name, {}), META)
        if problem:
            return f"{path / name}: {problem}"
    return None


def _verified(path: Path) -> None:
    problem = checkpoint_problem(path)
    if problem:
        raise IntegrityError(f"{problem}; build it again with finevln pretrain-vlm --force")


def load_pretrained(vlm: Any, path: str | Path, expected: dict[str, Any]) -> dict[str, Any]:
    """Load a pretrained checkpoint into ``vlm``; refuse one built for another config,
    head-query count, tokenizer or vision tower, naming the differing fields."""
    from safetensors.torch import load_file

    path = Path(path)
    for name in (META, WEIGHTS):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path}: not a pretrained VLM checkpoint (missing {name}); build one with "
                                    "finevln pretrain-vlm")
    meta = read_json(path / META)
    diffs = dict_differences(meta.get("identity", {}), expected)
    if diffs:
        raise ConfigError(f"{path}: the pretrained VLM was built for another config or tokenizer; refusing to load it. "
                          "Differences: " + "; ".join(diffs[:10]))
    _verified(path)
    vlm.load_state_dict(load_file(str(path / WEIGHTS)), strict=True)
    return meta


def load_answer_head(path: str | Path, hidden: int) -> AnswerHead:
    from safetensors.torch import load_file

    head = AnswerHead(hidden)
    _verified(Path(path))
    head.load_state_dict(load_file(str(Path(path) / HEAD_WEIGHTS)), strict=True)
    return head


def ensure_pretrained_for(configs: list[Any], *, log: Callable[[str], None] = print, progress: bool = True,
                          threads: int = 0) -> list[Path]:
    """Build, once each, the pretrained VLMs that experiment configs with ``grounding.pretrain``
    (and no explicit checkpoint) start from: ``demo`` and ``reproduce`` call this before they
    start training jobs, so parallel jobs never wait on one another's pretraining. ``threads``
    > 0 lets this one process use that many torch threads (the cores the jobs will use)."""
    todo: dict[str, Any] = {}
    for cfg in configs:
        if cfg.grounding.pretrain and not cfg.grounding.checkpoint:
            key = config_hash({"root": str(cfg.data.root), "tower": str(cfg.data.tower_dir()),
                               "backbone": to_dict(cfg.backbone), "grounding": _pretrain_fields(cfg.grounding)})
            todo.setdefault(key, cfg)
    if not todo:
        return []
    with torch_threads(threads):
        return [ensure_pretrained_vlm(c.data.root, c.data.tower_dir(), c.backbone, c.grounding, log=log, progress=progress)
                for c in todo.values()]


def ensure_cotrain_banks(configs: list[Any], *, log: Callable[[str], None] = print, progress: bool = True,
                         threads: int = 0) -> list[int]:
    """Build, once each, the training houses' question banks that configs with grounding
    co-training read (``demo`` calls this before it starts the training jobs, so they never
    wait on one another's bank). Returns each bank's question count."""
    todo: dict[str, Any] = {}
    for cfg in configs:
        if cfg.grounding.cotrain_weight > 0:
            key = config_hash({"root": str(cfg.data.root), "tower": str(cfg.data.tower_dir()),
                               "tokens": cfg.backbone.vlm.max_instruction_tokens, "bank": _bank_fields(cfg.grounding, "train")})
            todo.setdefault(key, cfg)
    counts = []
    with torch_threads(threads):
        for cfg in todo.values():
            tower, tower_hash = load_tower_with_hash(Path(cfg.data.tower_dir()))
            bank = ensure_bank(Path(cfg.data.root), "train", cfg.grounding, tower, tower_hash,
                               cfg.backbone.vlm.max_instruction_tokens, log=log, progress=progress)
            counts.append(len(bank))
    return counts


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """This process's torch threads set to ``threads`` (> 0; 0 leaves them) for the block, then
    restored: the cores parallel jobs will use, lent to work done once before they start."""
    before = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
