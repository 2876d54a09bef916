"""Quality and speed of the learned world model against the simulator, on held-out houses.

1. Trains (or finds finished) the learned world model of ``--budget`` on that budget's
   training demonstrations (``finevln.worldmodels.learned.train``): training time per epoch.
2. On ``val_unseen`` (houses it never saw), from anchors o_t, rolls out the demonstrated next
   H = 10 actions with the learned model and with the simulator (the true rollout):
   per-step PSNR and f_enc patch-feature cosine (the frozen vision tower) against the
   simulator's frames, for the learned model and for the copy-the-last-frame baseline
   (o_t repeated); rollout frames per second of both.
3. Counterfactuals: ``prepare_episode`` of the same val_unseen episodes with the simulator
   world model (simulator boxes) and with the learned one (the landmark re-detected on the
   generated frame by the tower's semantic classes): the landmark-feature cosine of each
   negative to its positive y, the share of anchors that get a negative, and the cosine of
   the learned negative to the simulator's at the same anchor.
4. A picture of a few rollouts, simulator above learned (``--png``).

    python benchmarks/world_model.py [--data DIR] [--budget D70] [--episodes 20] [--png docs/img/world_model_rollouts.png]

Without ``--data``: data/embedded where the demo (``finevln demo``) has built it, else the tiny
preset's data root (data/tiny, built here in about a minute if missing) with a smoke-size run
(one short epoch, a few episodes; the numbers mean nothing there).

Prints a Markdown table, then one JSON line (``psnr_gain_over_copy_db`` and
``feature_cosine_gain_over_copy``: goals > 0).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

H = 10


def psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame PSNR (dB) of uint8 frames ``(n, H, W, 3)``."""
    mse = ((a.astype(np.float64) - b.astype(np.float64)) ** 2).reshape(len(a), -1).mean(1)
    return 10 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-10))


def feature_cosine(tower, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-frame mean over patches of the f_enc cosine."""
    fa, fb = tower.encode(a), tower.encode(b)
    return torch.nn.functional.cosine_similarity(fa, fb, dim=-1).mean(1).numpy()


def cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)


def picture(rows: list[tuple[str, np.ndarray, np.ndarray]], path: Path) -> None:
    """Per anchor: o_t then the 10 simulator frames (top) and the learned ones (below)."""
    from PIL import Image, ImageDraw

    h, w = rows[0][1].shape[1:3]
    label_w, gap = 110, 6
    canvas = Image.new("RGB", (label_w + (H + 1) * w, len(rows) * (2 * h + gap) + 18), "white")
    draw = ImageDraw.Draw(canvas)
    for k in range(H + 1):
        draw.text((label_w + k * w + 4, 3), "o_t" if k == 0 else f"t+{k}", fill="black")
    for r, (name, sim, learned) in enumerate(rows):
        y = 18 + r * (2 * h + gap)
        for i, (frames, who) in enumerate(((sim, "simulator"), (learned, "learned"))):
            draw.text((4, y + i * h + h // 2 - 12), f"{name}\n{who}", fill="black")
            for k, f in enumerate(frames):
                canvas.paste(Image.fromarray(f), (label_w + k * w, y + i * h))
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)


# the smoke-size run on the tiny preset (--data absent and no data/embedded)
TINY_DEFAULTS = dict(budget="D30", epochs=1, samples_per_epoch=64, episodes=2, cf_episodes=1,
                     png=str(ROOT / "data" / "tiny" / "world_model_rollouts.png"))
EMBEDDED_DEFAULTS = dict(budget="D70", epochs=3, samples_per_epoch=2048, episodes=20, cf_episodes=8,
                         png=str(ROOT / "docs/img/world_model_rollouts.png"))


def default_data(args: argparse.Namespace) -> Path:
    """``--data``, else data/embedded when built, else the tiny preset's root (built if missing);
    the options left unset take that data's defaults."""
    embedded = ROOT / "data" / "embedded"
    if args.data:
        data, defaults = Path(args.data), EMBEDDED_DEFAULTS
    elif (embedded / "dataset.json").exists() and (embedded / "vision_tower").exists():
        data, defaults = embedded, EMBEDDED_DEFAULTS
    else:
        from finevln.build import ensure_pipeline

        data, defaults = ROOT / "data" / "tiny", TINY_DEFAULTS
        ensure_pipeline(data, preset="tiny", log=lambda m: print(m, file=sys.stderr))
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    return data


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="finevln generate directory with DATA/vision_tower (default: data/embedded if "
                    "built, else the tiny preset's data/tiny)")
    ap.add_argument("--budget", help="default D70 (tiny: D30)")
    ap.add_argument("--out", help="world-model folder (default DATA/world_model_<BUDGET>)")
    ap.add_argument("--epochs", type=int, help="default 3 (tiny: 1)")
    ap.add_argument("--samples-per-epoch", type=int, help="default 2048 (tiny: 64)")
    ap.add_argument("--vision-tower", help="default DATA/vision_tower")
    ap.add_argument("--episodes", type=int, help="val_unseen episodes (default 20; tiny: 2)")
    ap.add_argument("--cf-episodes", type=int, help="val_unseen episodes prepared for the negatives (default 8; tiny: 1)")
    ap.add_argument("--stride", type=int, default=4, help="anchor every STRIDE steps")
    ap.add_argument("--png", help="the rollouts picture (default docs/img/world_model_rollouts.png; tiny: "
                    "data/tiny/world_model_rollouts.png)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from finevln.datasets.reader import open_dataset
    from finevln.encoders.vision.tower import load_vision_tower
    from finevln.envs import make_env
    from finevln.worldmodels import RolloutContext, SimulatorWorldModel, build_world_model
    from finevln.worldmodels.learned.train import WorldModelTrainConfig, data_image_hw, train_world_model
    from finevln.worldmodels.learned.model import WorldModelNetConfig

    data = default_data(args)
    hw = data_image_hw(data)
    out = Path(args.out) if args.out else data / f"world_model_{args.budget}"
    cfg = WorldModelTrainConfig(budget=args.budget, epochs=args.epochs, samples_per_epoch=args.samples_per_epoch,
                                net=WorldModelNetConfig(image_hw=hw))
    t0 = time.perf_counter()
    report = train_world_model(data, out, cfg)
    meta = report.meta
    epoch_s = float(np.mean(meta["epoch_seconds"]))
    print(f"world model {meta['budget']}: {meta['episodes']} episodes, {meta['steps']} steps "
          f"({time.perf_counter() - t0:.0f} s here)", file=sys.stderr)
    wm = build_world_model("learned", checkpoint=out)
    tower = load_vision_tower(Path(args.vision_tower) if args.vision_tower else data / "vision_tower")

    source = open_dataset(data, "val_unseen")
    episodes = sorted(source.episodes, key=lambda e: e.episode_id)[: args.episodes]
    env = make_env(data, width=hw[1], height=hw[0])
    sim = SimulatorWorldModel(env)
    ps = {"learned": [], "copy": []}
    fc = {"learned": [], "copy": []}
    t_learned = t_sim = 0.0
    n_frames = 0
    shown = []
    for ei, ep in enumerate(episodes):
        demo = source.demonstration(ep.episode_id)
        rgb = np.asarray(demo.rgb)
        T = demo.num_frames - 1
        for t in range(0, T - H + 1, args.stride):
            ctx = RolloutContext(ep, t, demo.actions[:t], context_frames=rgb[max(0, t - 3): t + 1])
            actions = np.asarray(demo.actions[t: t + H], np.int64)
            a = time.perf_counter()
            truth = sim.rollout(ctx, actions).rgb
            b = time.perf_counter()
            gen = wm.rollout(ctx, actions).rgb
            c = time.perf_counter()
            t_sim, t_learned, n_frames = t_sim + b - a, t_learned + c - b, n_frames + H
            copy = np.repeat(rgb[t][None], H, 0)
            ps["learned"].append(psnr(gen, truth))
            ps["copy"].append(psnr(copy, truth))
            fc["learned"].append(feature_cosine(tower, gen, truth))
            fc["copy"].append(feature_cosine(tower, copy, truth))
            if len(shown) < 4 and t == args.stride * 2 and ei % 3 == 0:
                shown.append((f"{ep.episode_id.split('-')[-1]}, t={t}", np.concatenate([rgb[t][None], truth]),
                               np.concatenate([rgb[t][None], gen])))
    env.close()
    per_step = {k: np.stack(v).mean(0) for k, v in ps.items()}
    per_step_fc = {k: np.stack(v).mean(0) for k, v in fc.items()}
    anchors = len(ps["learned"])
    if shown:
        picture(shown, Path(args.png))

    # counterfactual negatives through the preparation pipeline, both world models
    from finevln.prepare.pipeline import PrepareConfig, build_components, prepare_episode

    vt = str(args.vision_tower or data / "vision_tower")
    cf = {}
    for name in ("simulator", "learned"):
        pcfg = PrepareConfig(world_model=name, vision_tower=vt,
                             world_model_path=str(out) if name == "learned" else None)
        comps = build_components(pcfg, data)
        vals, cf_arrays, counts, t1 = [], {}, {}, time.perf_counter()
        for ep in episodes[: args.cf_episodes]:
            arrays, m = prepare_episode(source.demonstration(ep.episode_id), comps, pcfg)
            ok = arrays["counterfactual_valid"][:, 0]
            vals.append(cos(arrays["counterfactual"][ok, 0], arrays["positive"][ok]))
            cf_arrays[ep.episode_id] = (arrays["counterfactual"][:, 0], ok, arrays["implicit_slot"] >= 0)
            for k, v in m["counterfactual_counts"].items():
                counts[k] = counts.get(k, 0) + v
        if getattr(comps.world_model, "env", None) is not None:
            comps.world_model.env.close()
        v = np.concatenate(vals) if vals else np.zeros(0)
        cf[name] = {"cosine_to_positive": float(v.mean()) if len(v) else float("nan"), "negatives": int(len(v)),
                    "counts": counts, "arrays": cf_arrays, "seconds": time.perf_counter() - t1}
    both = []
    for eid, (s_feat, s_ok, _) in cf["simulator"]["arrays"].items():
        l_feat, l_ok, _ = cf["learned"]["arrays"][eid]
        m = s_ok & l_ok
        both.append(cos(l_feat[m], s_feat[m]))
    both = np.concatenate(both) if both else np.zeros(0)
    rollouts = {k: max(1, cf[k]["counts"].get("rollouts", 0)) for k in cf}

    gain_db = float((per_step["learned"] - per_step["copy"]).mean())
    gain_fc = float((per_step_fc["learned"] - per_step_fc["copy"]).mean())
    print(f"## Learned world model vs the simulator (val_unseen, {len(episodes)} episodes, {anchors} anchors, "
          f"H = {H}; trained on {meta['budget']}: {meta['episodes']} episodes)\n")
    print("| step | PSNR learned (dB) | PSNR copy (dB) | f_enc cos learned | f_enc cos copy |")
    print("|---|---|---|---|---|")
    for k in range(H):
        print(f"| t+{k + 1} | {per_step['learned'][k]:.2f} | {per_step['copy'][k]:.2f} | "
              f"{per_step_fc['learned'][k]:.3f} | {per_step_fc['copy'][k]:.3f} |")
    print(f"| mean | {per_step['learned'].mean():.2f} | {per_step['copy'].mean():.2f} | "
          f"{per_step_fc['learned'].mean():.3f} | {per_step_fc['copy'].mean():.3f} |\n")
    print(f"| counterfactual negatives (t~ = t + H; {min(args.cf_episodes, len(episodes))} episodes) | simulator | learned |")
    print("|---|---|---|")
    print(f"| landmark-feature cosine to the positive y | {cf['simulator']['cosine_to_positive']:.3f} | "
          f"{cf['learned']['cosine_to_positive']:.3f} |")
    print(f"| negatives / rollouts | {cf['simulator']['negatives']} / {rollouts['simulator']} | "
          f"{cf['learned']['negatives']} / {rollouts['learned']} |")
    print(f"| landmark not found on the rollout frame | {cf['simulator']['counts'].get('not_detected', 0)} | "
          f"{cf['learned']['counts'].get('not_detected', 0)} |")
    print(f"| non-finite rollouts | {cf['simulator']['counts'].get('non_finite_rollout', 0)} | "
          f"{cf['learned']['counts'].get('non_finite_rollout', 0)} |")
    print(f"| cosine of the learned negative to the simulator's (same anchor, n = {len(both)}) | 1 | "
          f"{(both.mean() if len(both) else float('nan')):.3f} |\n")
    print("| speed | value |")
    print("|---|---|")
    print(f"| training time per epoch ({meta.get('samples_per_epoch')} windows, batch {cfg.batch_size}, "
          f"unroll {cfg.unroll}, {args.threads} thread) | {epoch_s:.1f} s |")
    print(f"| learned rollout | {n_frames / t_learned:.1f} frames/s |")
    print(f"| simulator rollout | {n_frames / t_sim:.1f} frames/s |")
    record = {
        "benchmark": "world_model", "budget": meta["budget"], "train_episodes": meta["episodes"],
        "val_unseen_episodes": len(episodes), "anchors": anchors, "horizon": H,
        "psnr_learned_db": round(float(per_step["learned"].mean()), 3),
        "psnr_copy_db": round(float(per_step["copy"].mean()), 3), "psnr_gain_over_copy_db": round(gain_db, 3),
        "psnr_gain_at_t+10_db": round(float(per_step["learned"][-1] - per_step["copy"][-1]), 3),
        "feature_cosine_learned": round(float(per_step_fc["learned"].mean()), 4),
        "feature_cosine_copy": round(float(per_step_fc["copy"].mean()), 4),
        "feature_cosine_gain_over_copy": round(gain_fc, 4),
        "cf_cosine_to_positive_simulator": round(cf["simulator"]["cosine_to_positive"], 4),
        "cf_cosine_to_positive_learned": round(cf["learned"]["cosine_to_positive"], 4),
        "cf_negatives_simulator": cf["simulator"]["negatives"], "cf_negatives_learned": cf["learned"]["negatives"],
        "cf_learned_to_simulator_cosine": round(float(both.mean()), 4) if len(both) else None,
        "train_seconds_per_epoch": round(epoch_s, 2), "samples_per_epoch": meta.get("samples_per_epoch"),
        "rollout_fps_learned": round(n_frames / t_learned, 1), "rollout_fps_simulator": round(n_frames / t_sim, 1),
        "world_model": wm.identity, "threads": args.threads,
    }
    print(json.dumps(record))


if __name__ == "__main__":
    main()
