"""Embedded benchmark throughput: env steps per second (RGB + depth + occlusion-tested boxes,
default 96 x 96) with 1 and 2 worker processes, and episodes generated per minute.

    python benchmarks/env_throughput.py [--steps 1500] [--episodes 16] [--width 96]

Prints a Markdown table and, as its last line, one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import tempfile
import time


def _steps_worker(args: tuple[int, int, int, int]) -> tuple[int, float, float]:
    seed, steps, width, height = args
    import numpy as np

    from finevln.envs.miniworld.houses import generate_house
    from finevln.envs.miniworld.env import EnvConfig, MiniWorldNavEnv

    env = MiniWorldNavEnv(EnvConfig(width=width, height=height, max_steps=10**9))
    spec = generate_house(f"bench{seed}", seed)
    env.load_scene(spec)
    cell = env.grid(0.1).free_cells()[0]
    env.set_pose(np.array([cell[0], 0.0, cell[1]]), 0.0)
    rng = np.random.default_rng(seed)
    actions = rng.choice([1, 1, 2, 3], size=steps)  # forward twice as often as each turn
    for a in actions[:50]:  # warm-up (texture upload, first frames)
        env.step(int(a))
    start, cpu = time.perf_counter(), time.process_time()
    for a in actions:
        obs = env.step(int(a))
        assert obs.rgb.shape == (height, width, 3) and obs.depth.shape == (height, width)
    return steps, time.perf_counter() - start, time.process_time() - cpu


def steps_per_second(workers: int, steps: int, width: int, height: int) -> tuple[float, float]:
    """(aggregate steps per wall second, steps per CPU second of one process)."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        # start every worker (spawn + imports) before timing: a barrier on a trivial task
        pool.map(time.sleep, [0.0] * workers)
        results = pool.map(_steps_worker, [(s, steps, width, height) for s in range(workers)])
    total = sum(n for n, _, _ in results)
    # aggregate throughput: all steps over the longest worker's stepping time
    return total / max(t for _, t, _ in results), total / sum(c for _, _, c in results)


def episodes_per_minute(episodes: int, width: int, height: int, workers: int) -> tuple[float, float]:
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset

    houses = max(1, episodes // 8)
    cfg = GenerateConfig(train_houses=houses, train_episodes_per_house=episodes // houses, val_seen_episodes=0,
                         val_unseen_houses=0, width=width, height=height, workers=workers)
    with tempfile.TemporaryDirectory() as root:
        t0 = time.perf_counter()
        summary = generate_dataset(root, cfg, progress=False)
        wall = time.perf_counter() - t0
    s = summary["splits"]["train"]
    return 60.0 * s["episodes"] / wall, s["frames"] / wall


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--width", type=int, default=96)
    parser.add_argument("--height", type=int, default=96)
    args = parser.parse_args(argv)
    one, cpu_rate = steps_per_second(1, args.steps, args.width, args.height)
    two, _ = steps_per_second(2, args.steps, args.width, args.height)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    epm, fps = episodes_per_minute(args.episodes, args.width, args.height, workers=2)
    res = f"{args.width}x{args.height}"
    rows = [
        ("env steps/s, 1 process (RGB + depth + boxes)", f"{one:.0f}"),
        ("env steps/s, 2 processes (sum)", f"{two:.0f}"),
        ("env steps per CPU-second of one process (independent of other load)", f"{cpu_rate:.0f}"),
        ("episodes generated per minute (2 workers, incl. start-up and writing)", f"{epm:.1f}"),
        ("frames generated per second (2 workers)", f"{fps:.0f}"),
    ]
    print(f"| measure ({res}, {os.cpu_count()} CPUs, {platform.machine()}, load average {load:.1f} at the end) | value |")
    print("| --- | --- |")
    for name, value in rows:
        print(f"| {name} | {value} |")
    print(json.dumps({"resolution": res, "cpus": os.cpu_count(), "steps_per_s_1proc": round(one, 1),
                      "steps_per_s_2proc": round(two, 1), "steps_per_cpu_s": round(cpu_rate, 1), "load_avg": round(load, 2),
                      "episodes_per_min": round(epm, 2), "frames_per_s": round(fps, 1)}))


if __name__ == "__main__":
    main()
