"""Held-out accuracy of the small VLM on a subset of grounding question types, every N steps.

A diagnostic of the pretraining stage (docs/grounding.md, "What held exist / where back"): it
trains the VLM of an experiment config and a fresh answer head on the chosen question types of
a cached training-house bank, and prints the accuracy on the held-out (val_unseen-house) bank
next to the majority answer. Nothing is written; one torch thread.

    python scripts/grounding_curve.py --types exist --steps 1000 backbone.vlm.init_std=0.1
    python scripts/grounding_curve.py --types exist,where,direction,near,closer,turn,doorway \
        --steps 750 --align-steps 300      # stage-1 alignment first
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import torch

from finevln.datasets.scenes import CATEGORIES
from finevln.envs.miniworld.views import SEMANTIC_CLASSES
from finevln.qa_pretraining.bank import GroundingBank, load_bank
from finevln.qa_pretraining.model import AnswerHead, evaluate_qa, qa_step
from finevln.qa_pretraining.pretrain import build_vlm, ensure_bank, load_tower_with_hash
from finevln.qa_pretraining.questions import QUESTION_TYPES
from finevln.train.config import load_experiment


def subset(bank: GroundingBank, types: list[int]) -> GroundingBank:
    keep = torch.isin(bank.qtypes, torch.tensor(types)).nonzero().squeeze(1)
    out = copy.copy(bank)
    for f in ("question_ids", "question_mask", "answers", "qtypes", "pairs", "uses_history"):
        setattr(out, f, getattr(bank, f)[keep])
    return out


class PerTypeAnswerHead(AnswerHead):
    """The answer head with a separate linear layer per question type (the same masked answers)."""

    def __init__(self, hidden: int) -> None:
        super().__init__(hidden)
        self.per_type = torch.nn.Parameter(torch.zeros(len(QUESTION_TYPES), *self.proj.weight.shape))
        torch.nn.init.normal_(self.per_type, std=self.proj.weight.std().item())

    def forward(self, pooled: torch.Tensor, qtypes: torch.Tensor) -> torch.Tensor:
        x = self.norm(pooled)
        logits = torch.einsum("bh,bah->ba", x, self.per_type[qtypes]) + self.proj.bias
        return logits.masked_fill(~self.valid[qtypes], torch.finfo(logits.dtype).min)


# the tower's semantic classes (SEMANTIC_CLASSES: floor, wall, ceiling, then one per entity category)
# named as the instructions name them ("traffic cone" for cone; a colour-free "box" for "{color} box")
LAYOUT_CLASSES = SEMANTIC_CLASSES[: len(SEMANTIC_CLASSES) - len(CATEGORIES)]
CLASS_NAMES = LAYOUT_CLASSES + tuple(spec["name"].replace("{color} ", "") for spec in CATEGORIES.values())


def align_projector(vlm, tower, bank: GroundingBank, steps: int, gen: torch.Generator, tau: float = 0.1) -> None:
    """A LLaVA-style stage-1 alignment before the questions: the projector (patch features -> H)
    and the text projection (frozen MiniLM word embeddings -> H) learn, with a class-weighted
    cross-entropy over cosines / tau, to put each patch token next to the projected name of the
    semantic class the frozen tower predicts for it (the tower's own head: 95% held-out patch
    accuracy). Category names only: the classes carry no colour."""
    from finevln.encoders.text import load_tokenizer

    if getattr(vlm, "text_proj", None) is None or not hasattr(vlm, "word_embeddings"):
        raise SystemExit("--align-steps needs backbone.vlm.text_embedding=minilm_frozen")
    tok = load_tokenizer()
    names = [torch.tensor(tok(n, add_special_tokens=False)["input_ids"]) for n in CLASS_NAMES]
    feats = bank.features
    with torch.no_grad():
        labels = torch.cat([tower.heads(feats[i:i + 256].float())[0].argmax(-1) for i in range(0, len(feats), 256)])
    freq = torch.bincount(labels.flatten(), minlength=len(CLASS_NAMES)).float()
    weight = (freq.sum() / freq.clamp(min=1)).sqrt()
    weight = weight / weight.mean()
    params = list(vlm.projector.parameters()) + list(vlm.text_proj.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01)
    for step in range(1, steps + 1):
        idx = torch.randint(len(feats), (32,), generator=gen)
        patches = torch.nn.functional.normalize(vlm.projector(feats[idx].float()), dim=-1)
        text = torch.stack([vlm.text_proj(vlm.word_embeddings[ids]).mean(0) for ids in names])
        logits = patches @ torch.nn.functional.normalize(text, dim=-1).T / tau
        loss = torch.nn.functional.cross_entropy(logits.flatten(0, 1), labels[idx].flatten(), weight=weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == steps:
            hit = logits.argmax(-1) == labels[idx]
            print(f"align {step}  loss {loss.item():.3f}  patch accuracy {hit.float().mean():.3f}  "
                  f"object patches {hit[labels[idx] >= len(LAYOUT_CLASSES)].float().mean():.3f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="config overrides, e.g. backbone.vlm.init_std=0.1")
    ap.add_argument("--config", default="experiments/base_discrete.yaml")
    ap.add_argument("--types", default="exist,where", help=f"comma-separated, of {','.join(QUESTION_TYPES)}")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first-types", default="", help="a curriculum: only these types for the first --first-steps steps")
    ap.add_argument("--first-steps", type=int, default=0)
    ap.add_argument("--train-accuracy", action="store_true", help="also print the accuracy on 2000 training questions")
    ap.add_argument("--per-type-answers", action="store_true",
                    help="one answer layer per question type instead of one shared over the answer words")
    ap.add_argument("--align-steps", type=int, default=0,
                    help="first align patch tokens with their class names for this many steps (align_projector)")
    ap.add_argument("--train-bank", help="a cached bank directory (default: the config's training-house bank)")
    ap.add_argument("--held-out-bank", help="default: the config's val_unseen-house bank")
    args = ap.parse_args()
    unknown = sorted((set(args.types.split(",")) | set(filter(None, args.first_types.split(",")))) - set(QUESTION_TYPES))
    if unknown:
        raise SystemExit(f"--types: unknown question type(s) {unknown}; known: {', '.join(QUESTION_TYPES)}")
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    cfg = load_experiment(args.config, args.overrides)
    tower, tower_hash = load_tower_with_hash(cfg.data.tower_dir())
    vlm = build_vlm(cfg.backbone, tower)

    def bank(path: str | None, split: str) -> GroundingBank:  # the config's cached bank (built if missing)
        return load_bank(path) if path else ensure_bank(Path(cfg.data.root), split, cfg.grounding, tower, tower_hash,
                                                        cfg.backbone.vlm.max_instruction_tokens, log=lambda m: None)

    types = [QUESTION_TYPES.index(t) for t in args.types.split(",")]
    train = subset(bank(args.train_bank, "train"), types)
    held = subset(bank(args.held_out_bank, "val_unseen"), types)
    first = subset(train, [QUESTION_TYPES.index(t) for t in args.first_types.split(",")]) if args.first_types else train
    gen = torch.Generator().manual_seed(args.seed)
    if args.align_steps:
        align_projector(vlm, tower, train, args.align_steps, gen)  # all of its views (subset keeps the features)
    head = PerTypeAnswerHead(vlm.hidden_size) if args.per_type_answers else AnswerHead(vlm.hidden_size)
    params = [p for p in list(vlm.parameters()) + list(head.parameters()) if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, betas=(0.9, 0.95), weight_decay=0.01)
    history = cfg.backbone.vlm.history_frames
    started, losses = time.time(), []
    for step in range(1, args.steps + 1):
        for g in opt.param_groups:
            g["lr"] = args.lr * min(1.0, step / max(1, args.warmup))
        bank = first if step <= args.first_steps else train
        batch = bank.batch(torch.randint(len(bank), (args.batch,), generator=gen), history)
        losses.append(qa_step(vlm, head, batch, opt, params)[0])
        if step % args.every == 0 or step == args.steps:
            table = evaluate_qa(vlm, head, held, history, torch.device("cpu"))
            cells = " ".join(f"{q} {r['accuracy']:.3f} (majority {r['majority']:.3f})" for q, r in table.items())
            if args.train_accuracy:  # the same on the first 2000 training questions: fitting vs transferring
                fit = evaluate_qa(vlm, head, train, history, torch.device("cpu"), limit=2000)
                cells += "  train " + " ".join(f"{q} {r['accuracy']:.3f}" for q, r in fit.items())
            print(f"step {step}  train loss {sum(losses) / len(losses):.3f}  held-out {cells}  {time.time() - started:.0f}s",
                  flush=True)
            losses = []


if __name__ == "__main__":
    main()
