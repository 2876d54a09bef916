"""Is a grounding question type learnable from the bank at all? A small question-conditioned
attention model (question embedding -> attention over the current frame's f_enc patches ->
answer), trained on one type of a cached training-house bank and scored on the held-out
(val_unseen-house) bank. If it beats the majority answer clearly where the small VLM does not,
the labels and features are fine and the VLM is what fails to learn (docs/grounding.md).

    python scripts/probe_grounding_bank.py exist [--minilm] [--config experiments/base_discrete.yaml]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torch import nn

from finevln.qa_pretraining.bank import GroundingBank
from finevln.qa_pretraining.pretrain import ensure_bank, load_tower_with_hash
from finevln.qa_pretraining.questions import QUESTION_TYPES
from finevln.train.config import load_experiment


class Probe(nn.Module):
    def __init__(self, vocab: int, feature_dim: int, patches: int, answers: int, width: int = 64,
                 minilm: bool = False) -> None:
        super().__init__()
        if minilm:  # the frozen MiniLM word embeddings the embedded VLM reads, and a learned projection
            from finevln.encoders.text import load_word_embeddings

            self.register_buffer("words", load_word_embeddings(), persistent=False)
            self.embed = nn.Sequential(nn.Embedding.from_pretrained(self.words, freeze=True),
                                       nn.Linear(self.words.shape[1], width))
        else:
            self.embed = nn.Embedding(vocab, width)
        self.patch = nn.Sequential(nn.Linear(feature_dim, width), nn.ReLU(), nn.Linear(width, width))
        self.pos = nn.Parameter(torch.zeros(patches, width))
        self.out = nn.Sequential(nn.Linear(2 * width, width), nn.ReLU(), nn.Linear(width, answers))

    def forward(self, feats: torch.Tensor, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        m = mask.float()[..., None]
        q = (self.embed(ids) * m).sum(1) / m.sum(1)
        p = self.patch(feats.float()) + self.pos
        att = torch.softmax((p @ q[:, :, None]).squeeze(-1), -1)
        return self.out(torch.cat([(att[..., None] * p).sum(1), q], -1))


def select(bank: GroundingBank, t: int):
    i = (bank.qtypes == t).nonzero().squeeze(1)
    return bank.features[2 * bank.pairs[i] + 1], bank.question_ids[i], bank.question_mask[i], bank.answers[i]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("qtype", choices=QUESTION_TYPES)
    ap.add_argument("--config", default="experiments/base_discrete.yaml", help="whose data root and bank to read")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--minilm", action="store_true", help="read the question through the frozen MiniLM word embeddings")
    ap.add_argument("--shuffle-labels", action="store_true", help="a control: training answers permuted")
    args = ap.parse_args()
    torch.set_num_threads(1)
    t = QUESTION_TYPES.index(args.qtype)
    cfg = load_experiment(args.config, [])
    tower, tower_hash = load_tower_with_hash(cfg.data.tower_dir())

    def bank(split: str) -> GroundingBank:  # the config's cached bank (built if missing)
        return ensure_bank(Path(cfg.data.root), split, cfg.grounding, tower, tower_hash,
                           cfg.backbone.vlm.max_instruction_tokens, log=lambda m: None)

    ftr, qtr, mtr, atr = select(bank("train"), t)
    fva, qva, mva, ava = select(bank("val_unseen"), t)
    torch.manual_seed(0)  # after the tower is built, so the probe's initialisation depends on nothing else
    if args.shuffle_labels:
        atr = atr[torch.randperm(len(atr))]
    answers = sorted(set(atr.tolist()) | set(ava.tolist()))
    index = {a: k for k, a in enumerate(answers)}
    ytr = torch.tensor([index[a] for a in atr.tolist()])
    yva = torch.tensor([index[a] for a in ava.tolist()])
    vocab = int(max(qtr.max(), qva.max())) + 1
    model = Probe(vocab, ftr.shape[-1], ftr.shape[1], len(answers), minilm=args.minilm)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], 1e-3)
    majority = max(float((yva == k).float().mean()) for k in range(len(answers)))
    started = time.time()
    for step in range(args.steps + 1):
        i = torch.randint(len(ytr), (args.batch,))
        loss = nn.functional.cross_entropy(model(ftr[i], qtr[i], mtr[i]), ytr[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 500 == 0:
            with torch.no_grad():
                acc = float((model(fva, qva, mva).argmax(-1) == yva).float().mean())
            print(f"{args.qtype} step {step}  held-out accuracy {acc:.3f} (majority {majority:.3f})  "
                  f"{time.time() - started:.0f}s", flush=True)


if __name__ == "__main__":
    main()
