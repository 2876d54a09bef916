"""Why does a trained discrete policy fail? Teacher-forced action confusion, the false-STOP
hazard, closed-loop stopping behaviour, and whether the goal is visible when the expert stops.

    python scripts/diagnose_policy.py runs/reproduce/042bd04adad052b0            # one run
    python scripts/diagnose_policy.py RUN --samples 1500 --eval-dir RUN/eval_val_unseen

Prints Markdown, then one JSON line:

1. the confusion matrix of greedy actions against the expert's on evenly spread frames of the
   run's training and validation splits (teacher forcing: the expert's own history);
2. the false-STOP hazard: the share of FORWARD frames on which the policy says STOP, and the
   chance that an episode of the training set's mean length gets through without one;
3. from the run's closed-loop evaluation (``finevln eval``): how many episodes called STOP,
   their step counts, NE next to the NE of stopping at the start (the floor a policy must beat);
4. the share of the training set's STOP frames in which the goal landmark (the last
   instruction landmark) has a detector box: a STOP the camera cannot see is hard to learn;
5. input reliance: the same validation frames with one input taken from another frame (the
   instruction with its landmark parse, the current view, or the frame history): accuracy, the
   expert action's NLL, and the share of frames whose greedy action does not change. A policy
   whose actions survive a swapped instruction does not read it.
6. with ``--pairs`` (a data root made with ``finevln generate ... shared_start=N``): the
   training episodes that share a start position and heading, at the step where their expert
   actions first differ. Up to there the members took the same actions from the same pose, so
   their view and history are the same and only the instruction can tell them apart; reported:
   how many groups part, at which step on average, the policy's accuracy on those frames, and
   the share of groups in which its greedy actions there differ at all.
7. with ``--probe``: a linear probe of grounding on the policy's head-query state (the
   grounding questions of ``finevln.grounding``; fitted on training-house questions, scored on
   val_unseen-house views), per question type next to the majority answer.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from finevln.core.actions import Action

ACTIONS = tuple(a.name.removeprefix("MOVE_").removeprefix("TURN_") for a in Action)  # STOP, FORWARD, LEFT, RIGHT
STOP, FORWARD = int(Action.STOP), int(Action.MOVE_FORWARD)


def spread_batches(dataset, samples: int, batch: int):
    """Batches of ``min(len(dataset), samples)`` frames evenly spread over the split."""
    import torch

    from finevln.train.loop import collate_of

    n = min(len(dataset), samples)
    idx = torch.linspace(0, len(dataset) - 1, n).long().tolist()
    for k in range(0, n, batch):
        yield collate_of(dataset)([dataset[i] for i in idx[k : k + batch]])


def confusion(policy, dataset, samples: int, batch: int = 64):
    import torch

    mat = torch.zeros(len(ACTIONS), len(ACTIONS), dtype=torch.long)
    goal_visible = []
    with torch.no_grad():
        for b in spread_batches(dataset, samples, batch):
            pred = policy.act(b).view(-1)
            for a, p in zip(b.action.view(-1).tolist(), pred.tolist()):
                mat[a, p] += 1
            stop = b.action.view(-1) == STOP
            if stop.any():
                last = b.landmark_valid.long().sum(1).clamp(min=1) - 1  # the goal landmark's slot
                vis = b.current_boxes_valid[torch.arange(len(last)), last]
                goal_visible += vis[stop].tolist()
    return mat, goal_visible


#: inputs swapped as a group by ``input_reliance``: everything derived from the instruction
#: (its tokens and FINE's landmark parse with the slots' current-view boxes), the current
#: view, the frame history
RELIANCE_GROUPS = {
    "instruction": ("instruction_ids", "instruction_mask", "landmark_text", "landmark_valid", "current_boxes",
                    "current_boxes_valid"),
    "current view": ("current_features",),
    "history": ("history_features", "history_mask"),
}


def input_reliance(policy, dataset, samples: int, batch: int = 64) -> dict[str, dict[str, float]]:
    """Accuracy, NLL of the expert action and agreement with the unperturbed greedy action
    when one input group comes from another frame: frames are evenly spread over the split,
    and within a batch each frame takes the group from the frame half a batch away (another
    episode for all but the shortest splits)."""
    import dataclasses

    import torch

    n = min(len(dataset), samples)
    names = ["as given", *(f"{g} swapped" for g in RELIANCE_GROUPS)]
    sums = {k: {"correct": 0.0, "nll": 0.0, "same": 0.0} for k in names}
    with torch.no_grad():
        for b in spread_batches(dataset, samples, batch):
            shift = max(1, b.batch_size // 2)
            target = b.action.view(-1)
            base = None  # the greedy actions on the real inputs ("as given" comes first)
            for name in names:
                group = RELIANCE_GROUPS.get(name.removesuffix(" swapped"), ())
                swapped = dataclasses.replace(b, **{f: getattr(b, f).roll(shift, 0) for f in group})
                logits = policy.backbone.logits(*policy.encode(swapped))[:, 0].float()  # (B, A)
                pred = logits.argmax(-1)
                base = pred if base is None else base
                sums[name]["correct"] += float((pred == target).sum())
                sums[name]["nll"] += float(torch.nn.functional.cross_entropy(logits, target, reduction="sum"))
                sums[name]["same"] += float((pred == base).sum())
    return {name: {"accuracy": v["correct"] / n, "nll": v["nll"] / n, "agreement": v["same"] / n}
            for name, v in sums.items()}


def shared_start_groups(dataset, data_root: Path) -> list[list[int]]:
    """Dataset indices of the first frames of training episodes that start at the same position
    and heading (``shared_start`` groups), one list per group of two or more."""
    import numpy as np

    from finevln.datasets.reader import open_dataset

    starts = {e.episode_id: (e.scene_id, tuple(np.round(e.start_position, 3)), round(float(e.start_yaw), 3))
              for e in open_dataset(data_root, "train").episodes}
    prepared = getattr(dataset, "prepared", dataset)  # a StoreDataset wraps the PreparedDataset
    first = {prepared.entries[int(ep)]["episode_id"]: i
             for i, (ep, t) in enumerate(zip(prepared._ep, prepared._t)) if t == 0}
    groups: dict[tuple, list[int]] = {}
    for eid, i in first.items():
        groups.setdefault(starts[eid], []).append(i)
    return [g for g in groups.values() if len(g) > 1]


def pair_divergence_frames(policy, dataset, groups: list[list[int]]) -> dict[str, float]:
    """Where the expert actions of a shared-start group first differ: after the same actions
    from the same pose the members have the same view and history, so only the instruction can
    tell them apart. The policy's accuracy on those frames, and the share of groups in which its
    greedy actions there differ (it tells the instructions apart at all)."""
    import torch

    from finevln.train.loop import collate_of

    prepared = getattr(dataset, "prepared", dataset)
    frames = told = correct = diverged = 0
    steps: list[int] = []
    with torch.no_grad():
        for g in groups:
            n = min(int(prepared.entries[int(prepared._ep[i])]["num_frames"]) for i in g)
            for t in range(n):
                b = collate_of(dataset)([dataset[i + t] for i in g])
                expert = b.action.view(len(g), -1)[:, 0]
                if len(set(expert.tolist())) > 1:
                    break
            else:
                continue  # one member's route is a prefix of the other's
            pred = policy.act(b).view(len(g), -1)[:, 0]
            diverged += 1
            steps.append(t)
            frames += len(g)
            correct += int((pred == expert).sum())
            told += int(len(set(pred.tolist())) > 1)
    return {"groups": len(groups), "groups_diverging": diverged,
            "mean_divergence_step": sum(steps) / len(steps) if steps else float("nan"),
            "accuracy": correct / frames if frames else float("nan"),
            "groups_policy_differs": told / diverged if diverged else float("nan")}


def stop_at_start_ne(data_root: Path, split: str) -> dict[str, float]:
    """NE of an agent that calls STOP at once: the start-goal distance of every episode."""
    from finevln.datasets.reader import open_dataset

    return {e.episode_id: math.dist(e.start_position, e.goal_position) for e in open_dataset(data_root, split).episodes}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="run directory (discrete policy) or checkpoint directory")
    ap.add_argument("--samples", type=int, default=1500, help="frames per split for the confusion matrix")
    ap.add_argument("--eval-dir", help="closed-loop results (default: RUN/eval_val_unseen)")
    ap.add_argument("--floor-split", default="val_unseen", help="split of the closed-loop results (for the stop-at-start NE)")
    ap.add_argument("--pairs", action="store_true",
                    help="also score the first frames of shared-start training episodes (shared_start=N data)")
    ap.add_argument("--probe", action="store_true", help="also fit the linear grounding probe on the query state")
    args = ap.parse_args()

    import torch

    from finevln.eval.evaluator import load_results
    from finevln.eval.agent import load_trained_run

    torch.set_num_threads(1)
    cfg, ckpt, policy, train_set, val_set = load_trained_run(args.run)
    if cfg.backbone.name != "discrete":
        raise SystemExit(f"{ckpt}: backbone {cfg.backbone.name!r}; this diagnosis is for the discrete policy")
    out: dict = {"run": str(args.run)}
    for name, ds in (("train", train_set), ("val", val_set)):
        if ds is None:
            continue
        mat, goal_visible = confusion(policy, ds, args.samples)
        recall = {a: float(mat[i, i] / mat[i].sum()) if mat[i].sum() else float("nan") for i, a in enumerate(ACTIONS)}
        false_stop = float(mat[FORWARD, STOP] / mat[FORWARD].sum()) if mat[FORWARD].sum() else float("nan")
        print(f"## {name}: teacher-forced greedy actions ({int(mat.sum())} frames)\n")
        print("| expert \\ policy | " + " | ".join(ACTIONS) + " | recall |")
        print("|---|" + "---|" * (len(ACTIONS) + 1))
        for i, a in enumerate(ACTIONS):
            print(f"| {a} | " + " | ".join(str(int(v)) for v in mat[i]) + f" | {100 * recall[a]:.0f}% |")
        print(f"\naccuracy {100 * float(mat.diag().sum() / mat.sum()):.1f}% (FORWARD share "
              f"{100 * float(mat[FORWARD].sum() / mat.sum()):.1f}%); STOP said on {100 * false_stop:.1f}% of FORWARD frames\n")
        out[name] = {"confusion": mat.tolist(), "recall": recall, "false_stop_per_forward": false_stop}
        if name == "train":
            # one STOP per demonstration: FORWARD frames per STOP frame = FORWARD steps of a mean episode
            survive = (1 - false_stop) ** (mat[FORWARD].sum() / mat[STOP].sum()) if mat[STOP].sum() else float("nan")
            seen = sum(goal_visible) / len(goal_visible) if goal_visible else float("nan")
            print(f"chance of no false STOP over the FORWARD steps of a mean episode: {100 * float(survive):.0f}%")
            print(f"goal landmark visible (detector box) on {100 * seen:.0f}% of {len(goal_visible)} STOP frames\n")
            out["no_false_stop_per_episode"] = float(survive)
            out["goal_visible_at_stop"] = seen
    probe = val_set if val_set is not None else train_set
    rel = input_reliance(policy, probe, args.samples)
    print(f"## input reliance ({'val' if val_set is not None else 'train'}, {min(len(probe), args.samples)} frames, "
          "one input from another frame)\n")
    print("| inputs | accuracy | NLL of the expert action | same action as with the real inputs |\n|---|---|---|---|")
    for name, v in rel.items():
        print(f"| {name} | {100 * v['accuracy']:.1f}% | {v['nll']:.3f} | {100 * v['agreement']:.1f}% |")
    print()
    out["input_reliance"] = rel
    if args.pairs:
        groups = shared_start_groups(train_set, Path(cfg.data.root))
        if not groups:
            raise SystemExit(f"{cfg.data.root}: no training episodes share a start (was it generated with shared_start=N?)")
        pf = pair_divergence_frames(policy, train_set, groups)
        print(f"## shared-start divergence frames (train, {pf['groups']} groups; the expert's actions part in "
              f"{pf['groups_diverging']}, at step {pf['mean_divergence_step']:.1f} on average)\n")
        print(f"accuracy on the frames where they part {100 * pf['accuracy']:.1f}%; the policy's actions there differ within "
              f"{100 * pf['groups_policy_differs']:.1f}% of those groups\n")
        out["shared_start_divergence"] = pf
    eval_dir = Path(args.eval_dir) if args.eval_dir else Path(args.run) / "eval_val_unseen"
    rows = load_results(eval_dir) if eval_dir.is_dir() else []
    if rows:
        floor = stop_at_start_ne(Path(cfg.data.root), args.floor_split)
        ne = sum(r["NE"] for r in rows) / len(rows)
        ne0 = sum(floor[r["episode_id"]] for r in rows if r["episode_id"] in floor) / len(rows)
        stopped = sum(bool(r["called_stop"]) for r in rows)
        steps = sorted(int(r["steps"]) for r in rows)
        print(f"## closed loop ({eval_dir}, {len(rows)} episodes)\n")
        print(f"called STOP in {stopped}; steps {steps}")
        print(f"NE {ne:.2f} m; stopping at the start would give {ne0:.2f} m; SR {100 * sum(r['SR'] for r in rows) / len(rows):.1f}, "
              f"OS {100 * sum(r['OS'] for r in rows) / len(rows):.1f}\n")
        out["closed_loop"] = {"episodes": len(rows), "called_stop": stopped, "NE": ne, "NE_stop_at_start": ne0,
                              "steps": steps}
    if args.probe:
        from finevln.grounding.config import GroundingConfig
        from finevln.grounding.pretrain import HELD_OUT_SPLIT, _tower, ensure_bank
        from finevln.grounding.probe import linear_probe

        g = cfg.grounding if cfg.grounding.used else GroundingConfig()
        tower, tower_hash = _tower(cfg.data.tower_dir())
        root, tokens = Path(cfg.data.root), cfg.backbone.vlm.max_instruction_tokens
        banks = [ensure_bank(root, s, g, tower, tower_hash, tokens, progress=False, log=lambda m: None)
                 for s in ("train", HELD_OUT_SPLIT)]
        probe = linear_probe(policy.backbone.vlm, *banks, cfg.backbone.vlm.history_frames)
        print("## linear grounding probe on the head-query state\n")
        print("| question | probe accuracy (held-out houses) | majority |\n|---|---|---|")
        for q, v in probe.items():
            print(f"| {q} | {v['probe_accuracy']:.3f} | {v['majority']:.3f} |")
        print()
        out["grounding_probe"] = probe
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
