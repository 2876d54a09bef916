"""Throughput of ``finevln prepare`` on the embedded default, on this machine's CPUs.

Measures (1) frames per second of the whole pipeline (parse, simulator boxes, f_enc,
depth geometry, positives, simulator counterfactuals, MiniLM, chunk writes), with and
without the counterfactual world model, and where the time goes; (2) store bytes per
episode and per frame; (3) the speed-up of running the frozen teachers once per frame
(what ``prepare`` does) over recomputing them for every (step, slot) sample that needs a
future frame (the naive per-sample way), on the same episodes; (4) the simulator world model's
counterfactual rollouts with their way to the first kept frame rendered against unrendered
(``EpisodeSteps.unobserved``), side by side, and that the frames are the same.

Data: ``--data DIR`` (a ``finevln generate`` directory, read with ``finevln.datasets.reader``),
else a few procedural houses from ``finevln.envs.miniworld.houses`` with scripted routes that scan
the room and walk (96 x 96 frames, the default resolution). f_enc: ``--vision-tower DIR``
(pretrained), else the default ``VisionTowerConfig`` with random weights (the same compute).

    python benchmarks/prepare_throughput.py [--data DIR] [--episodes 6] [--threads 2]

Prints a Markdown table, then one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from finevln.core.episodes import Demonstration, Episode  # noqa: E402
from finevln.core.actions import Action  # noqa: E402

F, L, R, S = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT), int(Action.STOP)


class Timed:
    """Wraps a component method and adds its wall time to ``totals[key]``."""

    def __init__(self, inner, method: str, key: str, totals: dict) -> None:
        self._inner, self._method, self._key, self._totals = inner, method, key, totals

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if name != self._method:
            return attr

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return attr(*a, **k)
            finally:
                self._totals[self._key] = self._totals.get(self._key, 0.0) + time.perf_counter() - t0

        return timed


def scripted_demos(root: Path, episodes: int, seed: int = 0):
    """Demonstrations in procedural houses: turn on the spot, walk, turn, walk (collisions
    are handled by the env). Returns (env, demos)."""
    from finevln.envs import make_env
    from finevln.datasets.scenes import save_scene
    from finevln.envs.miniworld.houses import generate_house

    rng = np.random.default_rng(seed)
    env = make_env(root, width=96, height=96)
    demos = []
    for k in range(episodes):
        spec = generate_house(f"bench{k}", 100 + k)
        save_scene(root, spec)
        names = tuple(e.name for e in sorted(spec.entities, key=lambda e: e.entity_id))
        r = spec.rooms[0]
        start = ((r.min_x + r.max_x) / 2, 0.0, (r.min_z + r.max_z) / 2)
        actions = []
        for _ in range(4):
            actions += [int(rng.choice([L, R]))] * int(rng.integers(2, 8)) + [F] * int(rng.integers(3, 9))
        actions.append(S)
        ep = Episode(f"b{k}", f"b{k}", spec.scene_id, "train", "", start, float(rng.uniform(0, 6.28)), start, 1.0,
                     (start,), 1.0)
        obs = [env.reset(ep)]
        for a in actions[:-1]:
            obs.append(env.step(a))
        visible = np.stack([o.visible for o in obs])
        # The instruction names the entities the route shows (3+ frames), in order of appearance.
        seen = [i for i in np.argsort(visible.argmax(0), kind="stable") if visible[:, i].sum() >= 3][:3]
        ep = dataclasses.replace(ep, instruction="walk to the " + ", then the ".join(names[i] for i in seen),
                                 landmark_ids=tuple(int(i) for i in seen), landmark_names=tuple(names[i] for i in seen))
        demos.append(Demonstration(
            episode=ep, actions=np.asarray(actions, np.int64), positions=np.stack([o.position for o in obs]),
            yaws=np.array([o.yaw for o in obs]), poses=np.stack([o.pose for o in obs]), intrinsics=obs[0].intrinsics,
            entity_ids=obs[0].entity_ids, entity_names=names, boxes=np.stack([o.boxes for o in obs]),
            visible=visible, _rgb=np.stack([o.rgb for o in obs]), _depth=np.stack([o.depth for o in obs])))
    return env, demos


class ListSource:
    def __init__(self, demos):
        self.by_id = {d.episode.episode_id: d for d in demos}
        self.episodes = [d.episode for d in demos]

    def demonstration(self, episode_id):
        return self.by_id[episode_id]


def components(tower_dir: str | None, env, totals: dict, world_model: bool):
    from finevln.backbones.small_vlm.processor import SmallVLMProcessor
    from finevln.worldmodels import SimulatorWorldModel
    from finevln.prepare.detection import SimulatorDetector
    from finevln.prepare.geometry import DepthGeometryTeacher
    from finevln.prepare.parsing import GroundTruthParser
    from finevln.prepare.pipeline import Components
    from finevln.prepare.teachers import VisionTowerTeacher
    from finevln.encoders.text import MiniLMTextEncoder, load_tokenizer
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig, load_vision_tower

    if tower_dir:
        tower, ident = load_vision_tower(tower_dir), f"pretrained:{tower_dir}"
    else:
        torch.manual_seed(0)
        tower, ident = VisionTower(VisionTowerConfig()).eval().requires_grad_(False), "random-init default VisionTowerConfig"
    gt = GroundTruthParser()
    comps = Components(
        parse=lambda ep: gt.parse(ep.instruction, ep),
        detector=Timed(SimulatorDetector(), "detect_batch", "detector", totals),
        semantic=Timed(VisionTowerTeacher(tower, identity=ident), "encode", "f_enc", totals),
        geometry=Timed(DepthGeometryTeacher(), "patch_features", "f_geo", totals),
        text_encoder=Timed(MiniLMTextEncoder(), "encode", "minilm", totals),
        processor=SmallVLMProcessor(128, tokenizer=load_tokenizer(), tower=tower),
        world_model=Timed(SimulatorWorldModel(env), "rollout", "world_model", totals) if world_model else None,
        identities={"parser": "gt"})
    return comps, tower


def per_sample_recompute(demos, store_dir: Path, split: str, semantic, geometry, max_slots: int):
    """Teacher cost the naive way: every step re-encodes the future frames its slots and its
    positive need (one teacher call per sample), vs once per frame (one call per episode)."""
    from finevln.prepare.store import SplitStore, read_chunk

    store = SplitStore(store_dir, split)
    t0 = time.perf_counter()
    once_frames = 0
    for d in demos:
        rgb = d.rgb
        semantic.encode(rgb)
        geometry.patch_features(rgb, d.depth, d.intrinsics, (8, 8))
        once_frames += len(rgb)
    once = time.perf_counter() - t0
    t0 = time.perf_counter()
    sample_frames = 0
    for d in demos:
        arrays, _ = read_chunk(store.chunk_path(d.episode.episode_id))
        for t in range(d.num_frames):
            need = arrays["future_frame"][t, :max_slots]
            need = list(need[need >= 0]) + ([int(arrays["positive_frame"][t])] if arrays["positive_frame"][t] >= 0 else [])
            if not need:
                continue
            idx = np.asarray(need)
            semantic.encode(d.rgb[idx])
            geometry.patch_features(d.rgb[idx], d.depth[idx], d.intrinsics, (8, 8))
            sample_frames += len(idx)
    per_sample = time.perf_counter() - t0
    return once, once_frames, per_sample, sample_frames


def unobserved_prefix_speedup(env, demos) -> dict:
    """The simulator world model's counterfactual rollouts with the way to the first kept frame
    rendered (as before ``EpisodeSteps.unobserved``) and unrendered (now), interleaved episode by
    episode, on this process's CPU clock. The times and their ratio are of whole rollouts (the kept
    frames, rendered either way, included): what preparation pays per counterfactual, not the way
    alone. Both ways to o_t: replaying the demonstration's actions
    (a demonstration's anchors) and putting the agent at the recorded pose (a DAgger rollout's).
    The frames must be equal (``identical``)."""
    import contextlib

    from finevln.envs.base import EpisodeSteps
    from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions
    from finevln.worldmodels.base import RolloutContext
    from finevln.worldmodels.simulator import SimulatorWorldModel

    unobserved = EpisodeSteps.unobserved
    seconds = {(way, mode): 0.0 for way in ("replay", "pose") for mode in ("rendered", "unobserved")}
    identical = True
    try:
        for demo in demos:
            for way in ("replay", "pose"):
                frames = {}
                for mode in ("rendered", "unobserved"):
                    EpisodeSteps.unobserved = unobserved if mode == "unobserved" else (lambda self: contextlib.nullcontext())
                    model = SimulatorWorldModel(env)
                    t0, out = time.process_time(), []
                    for t in range(demo.num_frames - 1):
                        actions, keep = counterfactual_actions(demo.actions, t, CounterfactualConfig())
                        pose = (demo.positions[t], float(demo.yaws[t])) if way == "pose" else None
                        out.append(model.rollout(RolloutContext(demo.episode, t, demo.actions[:t], pose=pose), actions, keep).rgb)
                    seconds[(way, mode)] += time.process_time() - t0
                    frames[mode] = out
                identical &= all(np.array_equal(a, b) for a, b in zip(frames["rendered"], frames["unobserved"]))
    finally:
        EpisodeSteps.unobserved = unobserved
    return {"identical": bool(identical),
            **{f"{way}_rollouts_cpu_s": {m: round(seconds[(way, m)], 3) for m in ("rendered", "unobserved")}
               for way in ("replay", "pose")},
            **{f"{way}_rollouts_speedup": seconds[(way, "rendered")] / max(seconds[(way, "unobserved")], 1e-9)
               for way in ("replay", "pose")}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="finevln generate directory (default: scripted routes in procedural houses)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--vision-tower", help="pretrained tower folder (default: random-init default tower)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--naive-episodes", type=int, default=3,
                    help="episodes for the once-per-frame vs per-sample teacher comparison (the naive way is slow)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from finevln.prepare.parsing import ParserConfig
    from finevln.prepare.pipeline import PrepareConfig, prepare_split

    work = Path(tempfile.mkdtemp(prefix="prepare_bench_"))
    t0 = time.perf_counter()
    if args.data:
        from finevln.datasets.reader import open_dataset
        from finevln.envs import make_env

        ds = open_dataset(args.data, args.split)
        demos = [ds.demonstration(e.episode_id) for e in ds.episodes[: args.episodes]]
        for d in demos:
            d.rgb, d.depth  # load now: reading is not what is measured
        h, w = demos[0].rgb.shape[1:3]
        env = make_env(args.data, width=w, height=h)
        source = "data: " + args.data
    else:
        env, demos = scripted_demos(work / "data", args.episodes)
        source = f"{args.episodes} scripted routes in procedural houses"
    setup_s = time.perf_counter() - t0
    frames = sum(d.num_frames for d in demos)
    config = PrepareConfig(parser=ParserConfig(name="gt"))
    rows, results = [], {}
    for wm in (False, True):
        totals: dict = {}
        comps, _ = components(args.vision_tower, env, totals, wm)
        comps.semantic._inner.encode(demos[0].rgb[:8])  # warm-up: first calls allocate
        comps.text_encoder._inner.encode(["warm-up phrase"])
        out = work / ("store_wm" if wm else "store_nowm")
        t0 = time.perf_counter()
        report = prepare_split(ListSource(demos), out, args.split, config, comps, progress=False)
        wall = time.perf_counter() - t0
        m = report.manifest
        key = "with_world_model" if wm else "without_world_model"
        results[key] = {"seconds": wall, "frames_per_s": frames / wall, "stage_seconds": totals,
                        "store_bytes": m["counts"]["store_bytes"], "negatives": m["counts"]["counterfactual"].get("negatives", 0)}
        rows.append((key.replace("_", " "), f"{frames / wall:.1f}", f"{wall:.2f}",
                     ", ".join(f"{k} {v:.2f}" for k, v in sorted(totals.items(), key=lambda kv: -kv[1]))))
    sem, geo = comps.semantic._inner, comps.geometry._inner
    naive = demos[: args.naive_episodes]
    once, once_frames, per_sample, sample_frames = per_sample_recompute(naive, work / "store_wm", args.split, sem, geo, 18)
    store_bytes = results["with_world_model"]["store_bytes"]
    from finevln.train.sources.store import PreparedDataset, collate

    ds = PreparedDataset(work / "store_wm", args.split, num_slots=10, history=8, chunk=8)
    order = np.random.default_rng(0).permutation(len(ds))
    rates = []
    for _ in range(3):  # the first pass warms the allocator and the page cache; report the best
        t0 = time.perf_counter()
        for i in range(0, len(order), 32):
            collate([ds[int(j)] for j in order[i : i + 32]])
        rates.append(len(ds) / (time.perf_counter() - t0))
    loader_rate = max(rates[1:])
    prefix = unobserved_prefix_speedup(env, demos)
    print(f"## finevln prepare throughput ({source}; {frames} frames; torch threads {args.threads})\n")
    print("| pipeline | frames/s | seconds | time by stage (s) |\n| --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} |")
    print("\n| store | value |\n| --- | --- |")
    print(f"| bytes per episode | {store_bytes / len(demos):,.0f} |\n| bytes per frame | {store_bytes / frames:,.0f} |")
    print(f"\n| teachers (f_enc + depth geometry), {len(naive)} episodes | frame encodings | seconds |\n| --- | --- | --- |")
    print(f"| once per frame (prepare) | {once_frames} | {once:.2f} |\n| per sample (naive) | {sample_frames} | {per_sample:.2f} |")
    print(f"| speed-up | {sample_frames / max(once_frames, 1):.1f}x fewer | {per_sample / once:.1f}x |\n")
    print(f"Loader: {loader_rate:,.0f} samples/s (S = 10, 8 history frames, batches of 32, shuffled, one process, after a warm-up pass).\n")
    print("| world model counterfactual rollouts, the way to their first kept frame | rendered: CPU s | unrendered: CPU s | rollouts' speed-up |\n| --- | --- | --- | --- |")
    for way, what in (("replay", "replaying the demonstration (its anchors)"), ("pose", "at the recorded pose (DAgger's)")):
        c = prefix[f"{way}_rollouts_cpu_s"]
        print(f"| {what} | {c['rendered']:.2f} | {c['unobserved']:.2f} | {prefix[f'{way}_rollouts_speedup']:.2f}x |")
    print(f"\nframes identical either way: {prefix['identical']}\n")
    print(json.dumps({
        "source": source, "episodes": len(demos), "frames": frames, "threads": args.threads, "setup_s": setup_s,
        "frames_per_s_with_world_model": results["with_world_model"]["frames_per_s"],
        "frames_per_s_without_world_model": results["without_world_model"]["frames_per_s"],
        "stage_seconds_with_world_model": results["with_world_model"]["stage_seconds"],
        "store_bytes_per_episode": store_bytes / len(demos), "store_bytes_per_frame": store_bytes / frames,
        "teacher_comparison_episodes": len(naive), "teacher_once_per_frame_s": once, "teacher_per_sample_s": per_sample, "teacher_cache_speedup": per_sample / once,
        "teacher_frame_encodings": {"once_per_frame": once_frames, "per_sample": sample_frames},
        "counterfactual_negatives": results["with_world_model"]["negatives"], "loader_samples_per_s": loader_rate,
        "world_model_unobserved_prefix": prefix,
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
