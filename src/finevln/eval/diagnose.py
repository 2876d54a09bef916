"""Why does a trained policy fail? ``finevln diagnose RUN`` (and the experiment runner, for
experiments with a ``diagnose:`` section) prints Markdown, then one JSON line.

For a discrete policy:

1. the confusion matrix of greedy actions against the expert's on evenly spread frames of the
   run's training and validation splits (teacher forcing: the expert's own history);
2. the false-STOP hazard: the share of FORWARD frames on which the policy says STOP, and the
   chance that an episode of the training set's mean length gets through without one;
3. from the run's closed-loop evaluation (``finevln eval``): how many episodes called STOP,
   their step counts, NE next to the NE of stopping at the start (the floor a policy must beat),
   and how many of the others are stuck (their last >= 20 steps at one position: pressing FORWARD
   into a wall, or turning in place), the fixed point of a greedy policy whose inputs stop changing;
4. the share of the training set's STOP frames in which the goal landmark (the last
   instruction landmark) has a detector box: a STOP the camera cannot see is hard to learn;
5. input reliance: the same validation frames with one input taken from another frame (the
   instruction with its landmark parse, the current view, or the frame history): accuracy, the
   expert action's NLL, and the share of frames whose greedy action does not change. A policy
   whose actions survive a swapped instruction does not read it.
6. with ``pairs`` (a data root made with ``finevln generate ... shared_start=N``): the
   training episodes that share a start position and heading, at the step where their expert
   actions first differ. Up to there the members took the same actions from the same pose, so
   their view and history are the same and only the instruction can tell them apart; reported:
   how many groups part, at which step on average, the policy's accuracy on those frames, and
   the share of groups in which its greedy actions there differ at all.
7. with ``probe``: a linear probe of grounding on the policy's head-query state (the
   grounding questions of ``finevln.qa_pretraining``; fitted on training-house questions, scored on
   val_unseen-house views), per question type next to the majority answer;
8. the expert action's teacher-forced NLL on training and validation frames next to the action
   marginal's NLL (``finevln.eval.convergence``), and with ``convergence`` the same with the
   closed-loop SR / OS at every checkpoint the run kept (``train.keep_steps``).

What the policy read as its instruction (``data.instruction``: the original text, or the
goal-code control) is recorded with the diagnosis. docs/diagnosis.md says what each part tells.

For a continuous-trajectory policy: the stop head (``finevln.eval.diagnose_stop``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from finevln.core.actions import Action
from finevln.eval.frames import ACTIONS, spread_batches  # noqa: F401 (the diagnosis' own names)
from finevln.eval.diagnose_swaps import SWAPS_FILE, swap_rows, write_swaps

STOP, FORWARD = int(Action.STOP), int(Action.MOVE_FORWARD)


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


def input_reliance(policy, dataset, samples: int, batch: int = 64,
                   swaps: list[dict[str, Any]] | None = None) -> dict[str, dict[str, float]]:
    """Accuracy, NLL of the expert action and agreement with the unperturbed greedy action
    when one input group comes from another frame: frames are evenly spread over the split,
    and within a batch each frame takes the group from the frame half a batch away (another
    episode for all but the shortest splits). ``swaps``: a list that gets one row per frame
    with the instruction-swap counterfactual (``swap_rows``)."""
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
                if base is None:
                    base, base_probs = pred, logits.softmax(-1)
                elif swaps is not None and name == "instruction swapped":
                    swaps += swap_rows(b, shift, base_probs, logits.softmax(-1))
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


@dataclass(frozen=True)
class DiagnoseOptions:
    """What ``diagnose`` computes: ``samples`` frames per split (None: 1500 for the discrete
    policy, 3000 for the stop head), the shared-start pairs, the linear grounding probe, the
    convergence curve over the run's kept checkpoints."""

    samples: int | None = None
    pairs: bool = False
    probe: bool = False
    convergence: bool = False

    def __post_init__(self) -> None:
        if self.samples is not None and (isinstance(self.samples, bool) or not isinstance(self.samples, int)
                                         or self.samples < 1):
            raise ValueError(f"samples must be an integer >= 1, got {self.samples!r}")
        for name in ("pairs", "probe", "convergence"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")


def diagnose(run: str | Path, options: DiagnoseOptions = DiagnoseOptions(), *, eval_dir: str | Path | None = None,
             floor_split: str = "val_unseen", emit: Callable[[str], None] = print,
             closed_loop: Callable[[Path, Path], list[dict[str, Any]]] | None = None,
             out_dir: str | Path | None = None) -> dict[str, Any]:
    """Diagnose the trained run (or checkpoint directory) ``run``: ``emit`` gets the Markdown
    line by line, then the JSON line of the returned dict. ``eval_dir`` holds its closed-loop
    results on ``floor_split`` (default ``RUN/eval_val_unseen``). ``closed_loop(checkpoint,
    out_dir)``: how the convergence curve evaluates a kept checkpoint on ``floor_split``
    (default: every episode, ``finevln.eval.convergence.evaluator_closed_loop``). ``out_dir``: where
    the per-frame instruction swaps of a discrete policy go (``SWAPS_FILE``: the expert's frame,
    the greedy action as given and with another frame's instruction; ``finevln eval --rerun``
    shows them); None writes nothing."""
    from finevln.eval.agent import load_trained_run
    from finevln.eval.convergence import convergence_section, evaluator_closed_loop, nll_section

    cfg, ckpt, policy, train_set, val_set = load_trained_run(run)
    if cfg.backbone.name != "discrete":
        from finevln.eval.diagnose_stop import diagnose_stop

        out = diagnose_stop(run, cfg, ckpt, policy, train_set, val_set, options.samples or 3000, emit)
    else:
        out = {"run": str(run), "instruction": cfg.data.instruction}
        samples = options.samples or 1500
        _confusion_sections(policy, train_set, val_set, samples, out, emit)
        nll_section(policy, train_set, val_set, samples, out, emit)
        probe = val_set if val_set is not None else train_set
        swaps: list[dict[str, Any]] | None = [] if out_dir is not None else None
        _reliance_section(policy, probe, val_set is not None, samples, out, emit, swaps)
        if swaps is not None:
            split = cfg.data.val_split if val_set is not None else cfg.data.split
            out["instruction_swap_file"] = str(write_swaps(Path(out_dir) / SWAPS_FILE, swaps, probe, split))
        if options.pairs:
            _pairs_section(policy, train_set, Path(cfg.data.root), out, emit)
        eval_dir = Path(eval_dir) if eval_dir else Path(run) / "eval_val_unseen"
        _closed_loop_section(eval_dir, Path(cfg.data.root), floor_split, out, emit)
        if options.probe:
            _probe_section(cfg, policy, out, emit)
        if options.convergence:
            convergence_section(run, train_set, val_set, samples,
                                closed_loop or evaluator_closed_loop(cfg.data.root, floor_split), floor_split,
                                eval_dir, out, emit)
    emit(json.dumps(out))
    return out


def _confusion_sections(policy, train_set, val_set, samples: int, out: dict, emit: Callable[[str], None]) -> None:
    for name, ds in (("train", train_set), ("val", val_set)):
        if ds is None:
            continue
        mat, goal_visible = confusion(policy, ds, samples)
        recall = {a: float(mat[i, i] / mat[i].sum()) if mat[i].sum() else float("nan") for i, a in enumerate(ACTIONS)}
        false_stop = float(mat[FORWARD, STOP] / mat[FORWARD].sum()) if mat[FORWARD].sum() else float("nan")
        emit(f"## {name}: teacher-forced greedy actions ({int(mat.sum())} frames)\n")
        emit("| expert \\ policy | " + " | ".join(ACTIONS) + " | recall |")
        emit("|---|" + "---|" * (len(ACTIONS) + 1))
        for i, a in enumerate(ACTIONS):
            emit(f"| {a} | " + " | ".join(str(int(v)) for v in mat[i]) + f" | {100 * recall[a]:.0f}% |")
        emit(f"\naccuracy {100 * float(mat.diag().sum() / mat.sum()):.1f}% (FORWARD share "
             f"{100 * float(mat[FORWARD].sum() / mat.sum()):.1f}%); STOP said on {100 * false_stop:.1f}% of FORWARD frames\n")
        out[name] = {"confusion": mat.tolist(), "recall": recall, "false_stop_per_forward": false_stop}
        if name == "train":
            # one STOP per demonstration: FORWARD frames per STOP frame = FORWARD steps of a mean episode
            survive = (1 - false_stop) ** (mat[FORWARD].sum() / mat[STOP].sum()) if mat[STOP].sum() else float("nan")
            seen = sum(goal_visible) / len(goal_visible) if goal_visible else float("nan")
            emit(f"chance of no false STOP over the FORWARD steps of a mean episode: {100 * float(survive):.0f}%")
            emit(f"goal landmark visible (detector box) on {100 * seen:.0f}% of {len(goal_visible)} STOP frames\n")
            out["no_false_stop_per_episode"] = float(survive)
            out["goal_visible_at_stop"] = seen


def _reliance_section(policy, probe, is_val: bool, samples: int, out: dict, emit: Callable[[str], None],
                      swaps: list[dict[str, Any]] | None = None) -> None:
    rel = input_reliance(policy, probe, samples, swaps=swaps)
    emit(f"## input reliance ({'val' if is_val else 'train'}, {min(len(probe), samples)} frames, "
         "one input from another frame)\n")
    emit("| inputs | accuracy | NLL of the expert action | same action as with the real inputs |\n|---|---|---|---|")
    for name, v in rel.items():
        emit(f"| {name} | {100 * v['accuracy']:.1f}% | {v['nll']:.3f} | {100 * v['agreement']:.1f}% |")
    emit("")
    out["input_reliance"] = rel


def _pairs_section(policy, train_set, data_root: Path, out: dict, emit: Callable[[str], None]) -> None:
    groups = shared_start_groups(train_set, data_root)
    if not groups:
        raise ValueError(f"{data_root}: no training episodes share a start (was it generated with shared_start=N?)")
    pf = pair_divergence_frames(policy, train_set, groups)
    emit(f"## shared-start divergence frames (train, {pf['groups']} groups; the expert's actions part in "
         f"{pf['groups_diverging']}, at step {pf['mean_divergence_step']:.1f} on average)\n")
    emit(f"accuracy on the frames where they part {100 * pf['accuracy']:.1f}%; the policy's actions there differ within "
         f"{100 * pf['groups_policy_differs']:.1f}% of those groups\n")
    out["shared_start_divergence"] = pf


def _closed_loop_section(eval_dir: Path, data_root: Path, floor_split: str, out: dict,
                         emit: Callable[[str], None]) -> None:
    from finevln.eval.evaluator import load_results

    rows = load_results(eval_dir) if eval_dir.is_dir() else []
    if not rows:
        return
    floor = stop_at_start_ne(data_root, floor_split)
    ne = sum(r["NE"] for r in rows) / len(rows)
    ne0 = sum(floor[r["episode_id"]] for r in rows if r["episode_id"] in floor) / len(rows)
    stopped = sum(bool(r["called_stop"]) for r in rows)
    steps = sorted(int(r["steps"]) for r in rows)
    emit(f"## closed loop ({eval_dir}, {len(rows)} episodes)\n")
    emit(f"called STOP in {stopped}; steps {steps}")
    emit(f"NE {ne:.2f} m; stopping at the start would give {ne0:.2f} m; SR {100 * sum(r['SR'] for r in rows) / len(rows):.1f}, "
         f"OS {100 * sum(r['OS'] for r in rows) / len(rows):.1f}\n")
    stuck = stuck_episodes(rows)
    emit(f"stuck: {stuck['episodes']} of the {len(rows) - stopped} episodes that never called STOP end with "
         f">= {STUCK_STEPS} steps without moving ({stuck['forward_blocked']} pressing FORWARD into a wall, "
         f"{stuck['turning']} turning in place or mixed, {stuck['unknown']} without recorded actions); "
         f"median still steps at the end {stuck['median_final_still_steps']}\n")
    out["closed_loop"] = {"episodes": len(rows), "called_stop": stopped, "NE": ne, "NE_stop_at_start": ne0,
                          "steps": steps, "stuck": stuck}


# an episode that ends with at least this many steps at one position is stuck (the step cap's 150
# steps leave a stuck greedy policy there for good: its view and history stop changing)
STUCK_STEPS = 20


def stuck_episodes(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The episodes that never called STOP and spent their last >= ``STUCK_STEPS`` steps at one
    position (``trajectory``: one [x, z] per step), split by what they did there (``actions``, the
    discrete action ids: all FORWARD = pressing into a wall head-on, where sliding cannot move it;
    else turning in place, or turns mixed with blocked FORWARDs; a continuous policy's moves, or an
    evaluation written before actions were recorded: unknown)."""
    counts = {"episodes": 0, "forward_blocked": 0, "turning": 0, "unknown": 0}
    still: list[int] = []
    for r in rows:
        if r["called_stop"]:
            continue
        t = r["trajectory"]
        k = 0
        while k + 1 < len(t) and t[-1 - k] == t[-2 - k]:
            k += 1
        if k < STUCK_STEPS:
            continue
        counts["episodes"] += 1
        still.append(k)
        last = (r.get("actions") or [])[-k:]
        if not last or not all(isinstance(a, int) for a in last):
            counts["unknown"] += 1
        elif all(a == FORWARD for a in last):
            counts["forward_blocked"] += 1
        else:
            counts["turning"] += 1
    still.sort()
    return {**counts, "median_final_still_steps": still[len(still) // 2] if still else 0}


def _probe_section(cfg, policy, out: dict, emit: Callable[[str], None]) -> None:
    from finevln.qa_pretraining.config import GroundingConfig
    from finevln.qa_pretraining.pretrain import HELD_OUT_SPLIT, ensure_bank, load_tower_with_hash
    from finevln.qa_pretraining.probe import linear_probe

    g = cfg.grounding if cfg.grounding.used else GroundingConfig()
    tower, tower_hash = load_tower_with_hash(cfg.data.tower_dir())
    root, tokens = Path(cfg.data.root), cfg.backbone.vlm.max_instruction_tokens
    banks = [ensure_bank(root, s, g, tower, tower_hash, tokens, progress=False, log=lambda m: None)
             for s in ("train", HELD_OUT_SPLIT)]
    probe = linear_probe(policy.backbone.vlm, *banks, cfg.backbone.vlm.history_frames)
    emit("## linear grounding probe on the head-query state\n")
    emit("| question | probe accuracy (held-out houses) | majority |\n|---|---|---|")
    for q, v in probe.items():
        emit(f"| {q} | {v['probe_accuracy']:.3f} | {v['majority']:.3f} |")
    emit("")
    out["grounding_probe"] = probe


def headline(out: dict[str, Any]) -> dict[str, Any]:
    """The diagnosis numbers an experiment's summary row keeps (the report's diagnosis table):
    actions changed by an instruction, a view and a history swap, the expert NLL's rise under
    the instruction swap, teacher-forced accuracy, the train / val expert NLL and the action
    marginal's, what the policy read (``instruction``), the grounding probe per question type,
    the share of shared-start pairs told apart, the share of evaluated episodes that ended stuck
    (``stuck``, where the closed loop was read), and the convergence curve where there is one."""
    rel = out.get("input_reliance")
    if not rel:
        return {}
    probe = out.get("grounding_probe", {})
    nll = out.get("action_nll", {})
    h: dict[str, Any] = {
        "changed_under_swap": 1 - rel["instruction swapped"]["agreement"],
        "nll_rise": rel["instruction swapped"]["nll"] - rel["as given"]["nll"],
        "teacher_forced_accuracy": rel["as given"]["accuracy"],
        "changed_under_view_swap": 1 - rel["current view swapped"]["agreement"] if "current view swapped" in rel else None,
        "changed_under_history_swap": 1 - rel["history swapped"]["agreement"] if "history swapped" in rel else None,
        "train_nll": nll.get("train", {}).get("nll"), "val_nll": nll.get("val", {}).get("nll"),
        "marginal_nll": nll.get("val", nll.get("train", {})).get("marginal_nll"),
        "instruction": out.get("instruction", "original"),
        **{f"probe_{q}": probe.get(q, {}).get("probe_accuracy") for q in ("exist", "where", "direction")},
        "pairs_told_apart": out.get("shared_start_divergence", {}).get("groups_policy_differs")}
    closed = out.get("closed_loop", {})
    if closed.get("stuck") is not None and closed.get("episodes"):
        h["stuck"] = closed["stuck"]["episodes"] / closed["episodes"]
    if out.get("convergence"):
        h["convergence"] = out["convergence"]
    return h


def diagnosis_table(rows: list[dict[str, Any]]) -> str:
    """One line per diagnosed run (rows with a ``diagnosis``, ``finevln.eval.diagnose.headline``),
    in row order: its recipe (the row record's ``recipe``, else its method; "goal code" where it
    read the goal-code control instead of the instruction), budget, updates, the evaluation's
    SR / NE / OS, the share of its episodes that ended stuck, the share of actions an instruction
    swap changes and the expert NLL's rise under it, the shares a view and a history swap change, the train / val expert NLL against the
    action marginal's, the grounding probe, the shared-start pairs told apart, training time."""
    def share(v: float | None, digits: int = 2) -> str:
        return "-" if v is None else f"{v:.{digits}f}"

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{100 * v:.1f}%"

    lines = ["| run | recipe | budget | updates | SR | NE | OS | stuck | actions changed by an instruction swap | "
             "NLL rise | ... by a view / history swap | train / val NLL (marginal) | probe exist / where / direction | "
             "pairs told apart | train min |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    seeds = len({int(r["seed"]) for r in rows}) > 1
    for r in rows:
        d = r.get("diagnosis")
        if not d:
            continue
        name = f"{r['row']} (seed {r['seed']})" if seeds else r["row"]
        probe = " / ".join(share(d.get(f"probe_{q}")) for q in ("exist", "where", "direction"))
        pairs = pct(d.get("pairs_told_apart"))
        recipe = str(r.get("recipe", r["method"])) + (" (goal code)" if d.get("instruction") == "goal_code" else "")
        swaps = f"{pct(d.get('changed_under_view_swap'))} / {pct(d.get('changed_under_history_swap'))}"
        nll = (f"{share(d.get('train_nll'), 3)} / {share(d.get('val_nll'), 3)} ({share(d.get('marginal_nll'), 3)})"
               if d.get("train_nll") is not None else "-")
        lines.append(f"| {name} | {recipe} | D{r['budget']} | {r.get('train_steps', '-')} | "
                     f"{100 * r['SR']:.1f} | {r['NE']:.2f} | {100 * r['OS']:.1f} | {pct(d.get('stuck'))} | "
                     f"{100 * d['changed_under_swap']:.1f}% | "
                     f"{d['nll_rise']:+.4f} | {swaps} | {nll} | {probe} | {pairs} | {r.get('train_seconds', 0) / 60:.0f} |")
    return "\n".join(lines)
