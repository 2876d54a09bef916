"""Training the learned world model (``finevln train-world-model``) on the demonstrations of
one budget of the *training split only*: D30's model sees only D30's episodes (the budget
file of ``finevln.datasets.budgets``), so negatives made with it leak nothing of the episodes
a smaller budget leaves out, nor of any validation scene.

Samples are windows of a demonstration: the context frames up to o_t (the first frame
repeated before the episode start), the previous action, ``unroll`` actions a_t .. and the
frames they produce. The network is unrolled on its own predictions for ``unroll`` steps (so
it learns to continue from generated frames, as in an H = 10 rollout) under an L1 loss.

Resumable: every ``save_every`` optimizer steps and at the end of every epoch, the weights,
the Adam moments (``train_state.safetensors``) and the position (``train_state.json``: epoch,
batch, step) are written atomically; a rerun of the same command continues from there and,
because each epoch's order is drawn from (seed, epoch), gives the same weights as an
uninterrupted run. The finished model is ``world_model.safetensors`` + ``world_model.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch.nn import functional as F

from finevln.core.config import NonNegInt, PosFloat, PosInt, config_hash, to_dict
from finevln.core.io import sha256_file
from finevln.worldmodels.learned.checkpoint import META, WEIGHTS, action_space, frames_to_tensor, read_meta, save_model, verified
from finevln.worldmodels.learned.model import NextFrameNet, WorldModelNetConfig

STATE_WEIGHTS = "train_state.safetensors"
STATE_META = "train_state.json"


@dataclass(frozen=True)
class WorldModelTrainConfig:
    budget: str = "D100"  # the demonstrations it is trained on (a budget of the train split)
    epochs: PosInt = 4
    batch_size: PosInt = 16
    lr: PosFloat = 2e-3
    weight_decay: float = 0.0
    unroll: PosInt = 2  # steps the loss unrolls on the model's own predictions
    # windows drawn (seeded, without replacement) per epoch; 0 = every window of the budget
    samples_per_epoch: NonNegInt = 0
    seed: int = 0
    save_every: PosInt = 100  # optimizer steps between resumable checkpoints
    max_episodes: NonNegInt = 0  # 0 = every episode of the budget (a smaller number: quick runs)
    net: WorldModelNetConfig = field(default_factory=WorldModelNetConfig)


@dataclass
class Clips:
    """Every demonstration of the budget, frames concatenated: ``rgb[starts[e] + u]`` is frame u."""

    rgb: np.ndarray  # (N, H, W, 3) uint8
    actions: np.ndarray  # (N,) int64 action taken at each frame
    episode_of: np.ndarray  # (N,) int64
    starts: np.ndarray  # (E,) first row of each episode
    episode_ids: list[str]


def budget_episodes(data_root: str | Path, budget: str) -> list[str]:
    """The budget's training episodes (writing the budget file if it is missing)."""
    from finevln.datasets.budgets import DEFAULT_BUDGETS, ensure_budgets, load_budget
    from finevln.datasets.reader import open_dataset

    source = open_dataset(data_root, "train")
    pairs = [(e.episode_id, e.scene_id) for e in source.episodes]
    if budget in DEFAULT_BUDGETS:
        ensure_budgets(data_root, pairs)
    return load_budget(data_root, budget)


def load_clips(data_root: str | Path, episode_ids: list[str], image_hw: tuple[int, int] | None = None) -> Clips:
    from finevln.datasets.reader import open_dataset

    source = open_dataset(data_root, "train")
    rgb, actions, owner, starts = [], [], [], []
    n = 0
    for e, eid in enumerate(episode_ids):
        demo = source.demonstration(eid)
        frames = np.asarray(demo.rgb)
        if image_hw is not None and tuple(frames.shape[1:3]) != tuple(image_hw):
            raise ValueError(f"{data_root}: episode {eid} has {frames.shape[1]}x{frames.shape[2]} frames, the world "
                             f"model is configured for {image_hw[0]}x{image_hw[1]} (world_model.net.image_hw)")
        starts.append(n)
        rgb.append(frames)
        actions.append(np.asarray(demo.actions, np.int64))
        owner.append(np.full(len(frames), e, np.int64))
        n += len(frames)
    if not rgb:
        raise ValueError(f"{data_root}: no training episodes for the world model")
    return Clips(np.concatenate(rgb), np.concatenate(actions), np.concatenate(owner), np.asarray(starts, np.int64),
                 list(episode_ids))


def windows(clips: Clips, unroll: int) -> np.ndarray:
    """Rows ``i`` (frame o_t) from which ``unroll`` actions stay inside the episode (not STOP)."""
    ends = np.append(clips.starts[1:], len(clips.rgb))  # one past each episode's last frame
    out = []
    for s, e in zip(clips.starts, ends):
        last_t = (e - s - 1) - unroll  # frames 0..T; actions a_t..a_{t+u-1} produce frames up to t+u <= T
        if last_t >= 0:
            out.append(np.arange(s, s + last_t + 1))
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def make_batch(clips: Clips, rows: np.ndarray, context: int, unroll: int, num_actions: int):
    """(context (B, c, 3, H, W), previous action (B,), actions (B, u), targets (B, u, 3, H, W))."""
    first = clips.starts[clips.episode_of[rows]]
    ctx_rows = np.maximum(rows[:, None] + np.arange(-context + 1, 1)[None], first[:, None])
    prev = np.where(rows > first, clips.actions[np.maximum(rows - 1, 0)], num_actions)
    act_rows = rows[:, None] + np.arange(unroll)[None]
    return (frames_to_tensor(clips.rgb[ctx_rows]), torch.as_tensor(prev), torch.as_tensor(clips.actions[act_rows]),
            frames_to_tensor(clips.rgb[act_rows + 1]))


def unrolled_loss(net: NextFrameNet, ctx, prev, actions, targets) -> torch.Tensor:
    frames, loss = ctx, 0.0
    for i in range(actions.shape[1]):
        pred = net(frames, prev, actions[:, i])
        loss = loss + F.l1_loss(pred, targets[:, i])
        frames = torch.cat([frames[:, 1:], pred[:, None]], 1)
        prev = actions[:, i]
    return loss / actions.shape[1]


def _adam_state(opt: torch.optim.Optimizer, params: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for i, p in enumerate(params):
        st = opt.state.get(p, {})
        for k in ("exp_avg", "exp_avg_sq", "step"):
            if k in st:
                v = st[k]
                out[f"{i}.{k}"] = (v if torch.is_tensor(v) else torch.tensor(float(v))).detach().clone().contiguous()
    return out


def _load_adam_state(opt: torch.optim.Optimizer, params: list[torch.Tensor], flat: dict[str, torch.Tensor]) -> None:
    for i, p in enumerate(params):
        if f"{i}.exp_avg" in flat:
            opt.state[p] = {k: flat[f"{i}.{k}"].clone() for k in ("step", "exp_avg", "exp_avg_sq") if f"{i}.{k}" in flat}


@dataclass
class TrainReport:
    out: Path
    meta: dict[str, Any]
    resumed_from_step: int = 0
    epoch_seconds: list[float] = field(default_factory=list)


def train_world_model(data_root: str | Path, out: str | Path, cfg: WorldModelTrainConfig, *,
                      progress: Callable[[int, int, float], None] | None = None,
                      stop_after_steps: int | None = None) -> TrainReport:
    """Train (or resume, or find finished) the world model of ``cfg.budget`` into ``out``.
    ``progress(step, total, loss)`` is called after each optimizer step; ``stop_after_steps``
    ends the run early with a resumable checkpoint (as a kill would)."""
    from safetensors.torch import load_file, save_file

    from finevln.core.io import atomic_write_json

    out = Path(out)
    episodes = budget_episodes(data_root, cfg.budget)
    if cfg.max_episodes:
        episodes = episodes[: cfg.max_episodes]
    run_hash = config_hash({"config": to_dict(cfg), "episodes": episodes})
    if (out / META).is_file():
        meta = read_meta(out)
        if meta.get("run_hash") == run_hash and meta.get("finished"):
            verified(out / WEIGHTS, meta.get("weights_sha256"), META)
            return TrainReport(out, meta, resumed_from_step=int(meta.get("steps", 0)))
    clips = load_clips(data_root, episodes, cfg.net.image_hw)
    rows = windows(clips, cfg.unroll)
    if not len(rows):
        raise ValueError(f"{data_root}: no demonstration of budget {cfg.budget} has {cfg.unroll + 1} frames")
    torch.manual_seed(cfg.seed)
    net = NextFrameNet(cfg.net)
    params = list(net.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    epoch_size = min(len(rows), cfg.samples_per_epoch) if cfg.samples_per_epoch else len(rows)
    per_epoch = -(-epoch_size // cfg.batch_size)
    total = per_epoch * cfg.epochs
    step, history, epoch_seconds = 0, [], []
    state_json = out / STATE_META
    if state_json.is_file():
        state = json.loads(state_json.read_text())
        if state.get("run_hash") != run_hash:
            raise ValueError(f"{state_json}: a run with other settings or episodes is in {out}; choose another --out "
                             "or delete it")
        net.load_state_dict(load_file(str(verified(out / WEIGHTS, state.get("weights_sha256"), STATE_META))))
        _load_adam_state(opt, params, load_file(str(verified(out / STATE_WEIGHTS, state.get("state_sha256"), STATE_META))))
        step, history, epoch_seconds = int(state["step"]), list(state["history"]), list(state["epoch_seconds"])
    resumed = step
    base_meta = {"budget": cfg.budget, "split": "train", "episodes": len(episodes),
                 "episode_hash": config_hash(sorted(episodes)), "data_root": str(Path(data_root).resolve()),
                 "train": to_dict(cfg), "run_hash": run_hash, "action_space": action_space(),
                 "windows": int(len(rows)), "samples_per_epoch": int(epoch_size)}

    def save(finished: bool) -> dict[str, Any]:
        meta = save_model(out, net, dict(base_meta, steps=step, finished=finished, history=history,
                                         epoch_seconds=epoch_seconds))
        tmp = out / (STATE_WEIGHTS + ".tmp")
        save_file(_adam_state(opt, params), str(tmp))
        state_sha256 = sha256_file(tmp)
        tmp.replace(out / STATE_WEIGHTS)
        atomic_write_json(state_json, {"run_hash": run_hash, "step": step, "history": history,
                                       "epoch_seconds": epoch_seconds, "weights_sha256": meta["weights_sha256"],
                                       "state_sha256": state_sha256})
        return meta

    net.train()
    while step < total:
        epoch, batch_i = divmod(step, per_epoch)
        order = np.random.default_rng([cfg.seed, epoch]).permutation(rows)[:epoch_size]
        t0, losses = time.perf_counter(), []
        for b in range(batch_i, per_epoch):
            sel = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            lr = cfg.lr * 0.5 * (1 + np.cos(np.pi * step / total))  # cosine decay
            for g in opt.param_groups:
                g["lr"] = lr
            loss = unrolled_loss(net, *make_batch(clips, sel, cfg.net.context, cfg.unroll, cfg.net.num_actions))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            step += 1
            losses.append(loss.item())
            if progress is not None:
                progress(step, total, losses[-1])
            if stop_after_steps is not None and step - resumed >= stop_after_steps and step < total:
                save(False)
                return TrainReport(out, read_meta(out), resumed_from_step=resumed, epoch_seconds=epoch_seconds)
            if step % cfg.save_every == 0 and step % per_epoch:
                save(False)
        # a resumed epoch's time covers only its remaining batches: scale it to a whole epoch
        epoch_seconds.append((time.perf_counter() - t0) * per_epoch / max(1, per_epoch - batch_i))
        history.append({"epoch": epoch + 1, "l1": float(np.mean(losses)) if losses else None})
        save(step >= total)
    meta = read_meta(out)
    if not meta.get("finished"):
        meta = save(True)
    return TrainReport(out, meta, resumed_from_step=resumed, epoch_seconds=epoch_seconds)


def data_image_hw(data_root: str | Path) -> tuple[int, int] | None:
    """(H, W) of the demonstrations from ``dataset.json`` (``resolution`` is [width, height])."""
    info = Path(data_root) / "dataset.json"
    if not info.is_file():
        return None
    res = json.loads(info.read_text()).get("resolution")
    return (int(res[1]), int(res[0])) if res else None


# Starting values per data preset (names of ``finevln generate --preset``; others: the defaults): the default
# network for the embedded benchmark; a narrow one-epoch run for the seconds-long tiny data.
PRESETS: dict[str, dict[str, Any]] = {
    "embedded": {},
    "one_room": {},
    "tiny": {"epochs": 1, "batch_size": 8, "unroll": 2, "save_every": 20,
             "net": {"channels": [8, 16, 16], "action_dim": 16}},
}
