"""The grounding questions during navigation: where the policy's VLM starts
(``grounding.pretrain``) and the co-training objective (``grounding.cotrain_weight``).

Neither uses demonstrations: the questions are about views of the training houses, answered from
simulator ground truth, the same for baseline and FINE.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from finevln.train.distributed import DistInfo
from finevln.train.objectives.base import ObjectiveBase, ObjectiveSetup, StepContext

if TYPE_CHECKING:
    from finevln.backbones.policy import FinePolicy, PolicyOutput
    from finevln.train.config import ExperimentConfig


def start_from_pretrained(policy: "FinePolicy", cfg: "ExperimentConfig", info: DistInfo,
                          log: Any = print) -> dict[str, Any]:
    """Load the grounding-pretrained checkpoint into the backbone's VLM (``grounding.pretrain``;
    built and cached on first use). Call before the policy moves to its device (it loads CPU
    weights). Returns what run.json records of it ({} without pretraining): the checkpoint's path
    (the co-training's answer head starts from it too) and its held-out accuracy."""
    g = cfg.grounding
    if not g.pretrain:
        return {}
    from finevln.qa_pretraining.pretrain import ensure_pretrained_vlm, identity, load_pretrained, load_tower_with_hash

    _, tower_hash = load_tower_with_hash(cfg.data.tower_dir())
    path = Path(g.checkpoint) if g.checkpoint else ensure_pretrained_vlm(
        cfg.data.root, cfg.data.tower_dir(), cfg.backbone, g, log=log, progress=cfg.train.progress and info.is_main)
    meta = load_pretrained(policy.backbone.vlm, path, identity(cfg.backbone, policy.backbone.vlm, tower_hash))
    return {"pretrained_vlm": str(path), "held_out_accuracy": meta.get("held_out_accuracy", {})}


class GroundingCoTraining(ObjectiveBase):
    """L += cotrain_weight * L_qa: each step, ``cotrain_batch`` questions of the training houses'
    bank, drawn as a pure function of (seed, step, rank) so a resumed run draws the same ones,
    answered by a training-only answer head over the head-query states (started from the
    pretrained checkpoint's head where the VLM was). The head is an optimiser group of its own
    ("qa", at the language model's rate), outside DDP (its gradients are averaged by hand) and
    saved in the checkpoint's per-rank state."""

    name = "grounding_cotrain"

    def __init__(self, policy: "FinePolicy", setup: ObjectiveSetup) -> None:
        super().__init__(policy, setup)
        from finevln.qa_pretraining.model import AnswerHead
        from finevln.qa_pretraining.pretrain import ensure_bank, load_answer_head, load_tower_with_hash

        cfg, info = setup.cfg, setup.info
        g = cfg.grounding
        tower, tower_hash = load_tower_with_hash(cfg.data.tower_dir())
        self.bank = ensure_bank(Path(cfg.data.root), "train", g, tower, tower_hash, cfg.backbone.vlm.max_instruction_tokens,
                                log=setup.log, progress=cfg.train.progress and info.is_main)
        hidden = policy.backbone.vlm.hidden_size
        pretrained = setup.start.get("pretrained_vlm")
        head = load_answer_head(pretrained, hidden) if pretrained else AnswerHead(hidden)
        self.head, self.info, self.device = head.to(setup.device), info, setup.device
        self.weight, self.batch_size = g.cotrain_weight, g.cotrain_batch
        self.history, self.seed, self.lr = cfg.backbone.vlm.history_frames, cfg.train.seed, cfg.train.lr_lm
        self.record = {"questions": len(self.bank)}

    def parameter_groups(self) -> dict[str, tuple[float, list[nn.Parameter]]]:
        return {"qa": (self.lr, list(self.head.parameters()))}

    def questions(self, policy: "FinePolicy", step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(L_qa, answer accuracy) on this step's questions."""
        from finevln.qa_pretraining.model import qa_loss

        gen = torch.Generator().manual_seed((self.seed * 1_000_003 + step) * 64 + self.info.rank)
        idx = torch.randint(len(self.bank), (self.batch_size,), generator=gen)
        return qa_loss(policy.backbone.vlm, self.head, self.bank.batch(idx, self.history, self.device))

    def loss(self, ctx: StepContext, out: "PolicyOutput") -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        with ctx.autocast:
            l_qa, accuracy = self.questions(ctx.policy, ctx.step)
        return {"qa": self.weight * l_qa}, {"L_qa": float(l_qa.detach()), "qa_acc": float(accuracy)}

    def after_backward(self, ctx: StepContext, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        """The head is outside DDP: average its gradients over ranks by hand."""
        if ctx.info.enabled:
            import torch.distributed as dist

            for p in self.head.parameters():
                if p.grad is not None:
                    dist.all_reduce(p.grad)
                    p.grad /= ctx.info.world_size
        return {}

    def state_dict(self) -> dict[str, Any]:
        return {"head": self.head.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "head" not in state:
            raise ValueError("the checkpoint holds no answer head of the grounding co-training")
        self.head.load_state_dict(state["head"])
