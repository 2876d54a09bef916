"""Latency and load of ``finevln serve`` over loopback (127.0.0.1).

Per-step server compute (decode + vision tower + policy, as the server reports it; with the
batching window, the vision and policy times of the batch the step ran in; the wait for the
window and the model lock is in the end-to-end time only) and end-to-end round trips through the
stdlib client, with 1 and 4 concurrent sessions (4 with the batching window and without it);
the HTTP overhead over calling ``PolicyService.step`` in process with the same request body; a
bounded load test (``--load-sessions`` x ``--load-steps``, stopped at ``--time-limit`` seconds)
with its error count and p99. Prints a Markdown table, then one JSON line.

Each robot is a client process of its own (``--clients thread``: threads of this process, which
share the server's GIL with it, so their own JSON and socket work delays the server and spreads
the arrivals a batch gathers). The 1-session, 4-session batched and 4-session one-at-a-time runs
take turns ``--rounds`` times, so a change of the shared machine's load enters all three alike.

Without ``--export`` it builds what it measures (reused from ``--work`` on a rerun): a few
generated episodes at the embedded default's 96 x 96 frames, a randomly initialised vision tower
of the default size and the FINE policy of experiments/base_discrete.yaml trained for one step
(latency does not depend on what the weights learned), exported. ``--preset tiny`` builds the
test-size policy instead (the smoke test). Frames are the generated episodes' expert frames;
where the policy reads detector boxes for l_t (FINE's default, with the simulator's ground-truth
detector) each step sends the simulator's boxes of the episode's landmarks, as ``finevln drive``
does.

    python benchmarks/serve_latency.py [--export DIR [--data ROOT]] [--steps 100] [--load-sessions 8]
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TINY_TOWER = dict(grid=4, width=32, depth=1, heads=4, stem_channels=(8, 16))


def pct(xs, q):
    return float(np.percentile(xs, q)) if xs else float("nan")


def build_data(root: Path, size: int, preset: str) -> Path:
    """A few generated episodes (``size`` x ``size`` frames) and a randomly initialised vision
    tower saved where training expects it; reused when already there."""
    from finevln.encoders.vision.pretrain import save_tower
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig
    from finevln.encoders.vision.views import num_semantic_classes
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset

    if not (root / "dataset.json").exists():
        generate_dataset(root, GenerateConfig.tiny(width=size, height=size, val_unseen_episodes_per_house=2,
                                                   rgb_format="png"), progress=False)
    if not (root / "vision_tower").exists():
        tower_cfg = TINY_TOWER if preset == "tiny" else {}
        tower = VisionTower(VisionTowerConfig(image_size=size, num_classes=num_semantic_classes(), **tower_cfg))
        save_tower(tower.eval(), root / "vision_tower", {"data_hash": "benchmark", "data_root": str(root)})
    return root


def build_export(work: Path, preset: str) -> Path:
    """The exported FINE discrete policy of experiments/base_discrete.yaml (``preset="tiny"``:
    the demo's tiny overrides), trained one step on ``build_data``'s episodes."""
    import torch

    from finevln.cli.demo import TINY_OVERRIDES
    from finevln.datasets.reader import open_dataset
    from finevln.encoders.vision.tower import load_vision_tower
    from finevln.serve.export import export_policy
    from finevln.train.config import load_experiment
    from finevln.train.sources.demos import DemonstrationDataset
    from finevln.train.loop import train

    out = work / "export"
    if (out / "manifest.json").exists():
        return out
    root = build_data(work / "data", 96 if preset == "default" else 64, preset)
    torch.manual_seed(0)
    overrides = [f"output_dir={work / 'run'}", f"data.root={root}", "data.val_split=", "data.budget=",
                 "grounding.pretrain=false", "grounding.cotrain_weight=0", "train.steps=1", "train.batch_size=4",
                 "train.warmup_steps=0", "train.ckpt_every=1", "train.progress=false", "train.log_every=100",
                 "backbone.discrete.rebalance=none", *(TINY_OVERRIDES if preset == "tiny" else ())]
    cfg = load_experiment(REPO / "experiments" / "base_discrete.yaml", overrides)
    data = open_dataset(root, "train")
    demos = [data.demonstration(e.episode_id) for e in data.episodes]
    ds = DemonstrationDataset(demos, load_vision_tower(root / "vision_tower"), num_slots=cfg.fine.num_slots,
                              history_frames=cfg.backbone.vlm.history_frames, chunk=1)
    train(cfg, resume=False, datasets=(ds, None))
    return export_policy(work / "run", out)


def episode_streams(root: Path, boxes_used: bool, num_slots: int, limit: int = 8) -> list[dict]:
    """Per episode: its instruction, its landmarks (the simulator's names, so slot j is landmark
    j) and its expert frames, each with the simulator's boxes of the landmarks it shows (None
    for a policy that reads no boxes)."""
    from finevln.datasets.reader import open_dataset

    data = open_dataset(root, "train")
    streams = []
    for ep in data.episodes[:limit]:
        demo = data.demonstration(ep.episode_id)
        ids = [int(i) for i in ep.landmark_ids][:num_slots]
        cols = {int(e): i for i, e in enumerate(demo.entity_ids)}
        ids = [e for e in ids if e in cols]
        frames = []
        for t in range(demo.num_frames):
            boxes = [{"slot": j, "box": [float(x) for x in demo.boxes[t, cols[e]]]} for j, e in enumerate(ids)
                     if bool(demo.visible[t, cols[e]])] if boxes_used else None
            frames.append((np.ascontiguousarray(demo.rgb[t]), boxes))
        streams.append({"instruction": ep.instruction, "landmarks": [demo.entity_names[cols[e]] for e in ids] or None,
                        "frames": frames})
    return streams


def client_loop(url, stream, steps, deadline) -> dict:
    """One robot: a session on ``stream``'s instruction, ``steps`` steps (reset at a stop), its
    round trips, the server's compute for each and the batch each ran in."""
    from finevln.serve.client import PolicyClient, ServerError

    r = {"rt": [], "server": [], "http": [], "errors": 0, "steps": 0, "batch": []}
    with PolicyClient(url) as c:
        try:
            sid = c.create_session(stream["instruction"], landmarks=stream["landmarks"])["session_id"]
        except (ServerError, OSError):
            r["errors"] += 1
            return r
        for k in range(steps):
            if time.monotonic() > deadline:
                break
            rgb, boxes = stream["frames"][k % len(stream["frames"])]
            try:
                reply = c.step(sid, rgb, boxes=boxes)
                r["rt"].append(c.last_roundtrip_ms)
                lat = reply["latency_ms"]  # compute: decode + vision tower + policy (not the window nor the lock)
                r["server"].append(lat["decode"] + lat["vision"] + lat["policy"])
                r["http"].append(c.last_roundtrip_ms - lat["server_total"])  # same request: no CPU-load drift
                r["batch"].append(reply.get("batch_size", 1))
                r["steps"] += 1
                if reply["stop"]:
                    c.reset(sid)
            except (ServerError, OSError):
                r["errors"] += 1
        try:
            c.delete(sid)
        except (ServerError, OSError):
            r["errors"] += 1
    return r


def client_process(spec: dict) -> int:
    """``--client``: one robot in a process of its own (as robots are: the server's process and
    its GIL are not shared with the load): reads its frames, prints ``ready``, starts on a line
    of stdin, prints its results as one JSON line."""
    import sys

    streams = episode_streams(Path(spec["root"]), spec["boxes"], spec["num_slots"])
    print("ready", flush=True)
    sys.stdin.readline()
    deadline = time.monotonic() + spec["seconds_left"]
    print(json.dumps(client_loop(spec["url"], streams[spec["index"] % len(streams)], spec["steps"], deadline)), flush=True)
    return 0


def run_sessions(url, n_sessions, steps, streams, deadline, clients=None):
    """``n_sessions`` robots stepping at once. ``clients`` = (data root, boxes sent, slots): each
    robot is a process of its own, started together; None: threads of this process (the smoke
    test's quick path; they share the server's GIL, which spreads the arrivals a batch gathers)."""
    import subprocess
    import sys

    if clients is None:
        results = [None] * n_sessions

        def worker(i):
            results[i] = client_loop(url, streams[i % len(streams)], steps, deadline)

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_sessions)]
        started = time.perf_counter()
        [t.start() for t in threads]
        [t.join() for t in threads]
    else:
        import os

        import finevln

        root, boxes, num_slots = clients
        src = str(Path(finevln.__file__).resolve().parents[1])  # the children import this finevln
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p)}
        procs = []
        for i in range(n_sessions):
            spec = {"url": url, "index": i, "steps": steps, "root": str(root), "boxes": boxes, "num_slots": num_slots,
                    "seconds_left": max(0.0, deadline - time.monotonic())}
            procs.append(subprocess.Popen([sys.executable, __file__, "--client", json.dumps(spec)], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True, env=env))
        for proc in procs:
            if proc.stdout.readline().strip() != "ready":
                raise SystemExit(f"a client process failed to start (exit {proc.wait()})")
        started = time.perf_counter()
        for proc in procs:
            proc.stdin.write("go\n")
            proc.stdin.flush()
        results = []
        for proc in procs:
            out, _ = proc.communicate()
            if proc.returncode != 0:
                raise SystemExit(f"a client process failed (exit {proc.returncode})")
            results.append(json.loads(out.strip().splitlines()[-1]))
    wall = time.perf_counter() - started
    merged = {k: sum((r[k] for r in results), []) for k in ("rt", "server", "http", "batch")}
    return {**merged, "errors": sum(r["errors"] for r in results), "steps": sum(r["steps"] for r in results),
            "wall_s": wall}


def merge_runs(runs: list[dict]) -> dict:
    """One run's figures from several (the rounds)."""
    merged = {k: sum((r[k] for r in runs), []) for k in ("rt", "server", "http", "batch")}
    return {**merged, **{k: sum(r[k] for r in runs) for k in ("errors", "steps", "wall_s")}}


def report(args, service, export, window, size, inproc, one, four, four_alone, load) -> None:
    """The Markdown table and the JSON line."""
    # per request, round trip minus the server's own time for it (JSON + HTTP + client + loopback);
    # the difference of two p50s taken at different moments drifts with the load on a shared CPU
    overhead = pct(one["http"], 50)
    overhead_diff = pct(one["rt"], 50) - pct(inproc, 50)
    rows = [("in process (PolicyService.step)", 1, inproc, None, 0, [1]),
            ("HTTP, 1 session", 1, one["rt"], one["server"], one["errors"], one["batch"]),
            (f"HTTP, 4 concurrent sessions (batching window {window:g} ms)", 4, four["rt"], four["server"],
             four["errors"], four["batch"]),
            ("HTTP, 4 concurrent sessions, one step at a time", 4, four_alone["rt"], four_alone["server"],
             four_alone["errors"], four_alone["batch"]),
            (f"load: {args.load_sessions} sessions x {args.load_steps} steps", args.load_sessions, load["rt"],
             load["server"], load["errors"], load["batch"])]
    print(f"finevln serve latency ({service.served['model']['backbone']}, {service.served['model']['parameters']:,} "
          f"inference parameters, {size['width']}x{size['height']} PNG frames, boxes sent: "
          f"{bool(service.agent.detect_boxes)}, torch threads {args.threads}, loopback)\n")
    print("| run | sessions | steps | end-to-end p50 (ms) | p95 | p99 | server compute p50 (ms) | p95 | mean batch | errors |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, n, rt, srv, err, batch in rows:
        s = srv if srv is not None else rt
        print(f"| {name} | {n} | {len(rt)} | {pct(rt, 50):.2f} | {pct(rt, 95):.2f} | {pct(rt, 99):.2f} | "
              f"{pct(s, 50):.2f} | {pct(s, 95):.2f} | {np.mean(batch):.2f} | {err} |")
    ratio = pct(four["rt"], 50) / pct(one["rt"], 50)
    print(f"\nHTTP overhead over in process, p50 per request (round trip - server time): {overhead:.2f} ms "
          f"(difference of the p50s: {overhead_diff:.2f} ms); 4 sessions / 1 session p50: {ratio:.2f}; load "
          f"throughput {load['steps'] / max(load['wall_s'], 1e-9):.1f} steps/s\n")
    print(json.dumps({
        "http_overhead_ms_p50": round(overhead, 3), "http_overhead_ms_p50_diff": round(overhead_diff, 3), "inprocess_ms_p50": round(pct(inproc, 50), 3),
        "e2e_ms_p50_1": round(pct(one["rt"], 50), 3), "e2e_ms_p95_1": round(pct(one["rt"], 95), 3),
        "server_ms_p50_1": round(pct(one["server"], 50), 3), "server_ms_p95_1": round(pct(one["server"], 95), 3),
        "e2e_ms_p50_4": round(pct(four["rt"], 50), 3), "e2e_ms_p95_4": round(pct(four["rt"], 95), 3),
        "server_ms_p50_4": round(pct(four["server"], 50), 3), "server_ms_p95_4": round(pct(four["server"], 95), 3),
        "e2e_ms_p50_4_unbatched": round(pct(four_alone["rt"], 50), 3), "p50_4_over_1": round(ratio, 3),
        "batch_window_ms": window, "mean_batch_4": round(float(np.mean(four["batch"])), 3) if four["batch"] else None,
        "boxes_sent": bool(service.agent.detect_boxes),
        "load_sessions": args.load_sessions, "load_steps": load["steps"], "load_errors": load["errors"],
        "errors": one["errors"] + four["errors"] + four_alone["errors"],
        "load_ms_p99": round(pct(load["rt"], 99), 3), "load_steps_per_s": round(load["steps"] / max(load["wall_s"], 1e-9), 1),
        "parameters": service.served["model"]["parameters"], "export": str(export)}))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--export", help="an exported policy (default: build one in --work)")
    p.add_argument("--data", help="a data root whose train episodes give the frames and boxes (default: the one "
                   "built in --work)")
    p.add_argument("--work",
                   help="where the policy and episodes are built and reused (default runs/bench_serve_latency; "
                        "runs/bench_serve_latency_tiny with --preset tiny)")
    p.add_argument("--preset", choices=("default", "tiny"), default="default",
                   help="the policy built without --export: the embedded default size, or the test size")
    p.add_argument("--steps", type=int, default=100, help="steps per session in the 1- and 4-session runs")
    p.add_argument("--load-sessions", type=int, default=8)
    p.add_argument("--load-steps", type=int, default=200)
    p.add_argument("--batch-window-ms", type=float, default=None, help="the server's batching window (default: "
                   "finevln serve's)")
    p.add_argument("--time-limit", type=float, default=300.0, help="seconds for the whole benchmark")
    p.add_argument("--threads", type=int, default=1, help="torch threads in the server")
    p.add_argument("--rounds", type=int, default=4, help="the 1-session, 4-session batched and 4-session one-at-a-time "
                   "runs take turns this many times (--steps split among them), so a change of the machine's load "
                   "enters all three alike")
    p.add_argument("--clients", choices=("process", "thread"), default="process",
                   help="each robot a process of its own (default, as robots are), or threads of the benchmark's "
                        "process, which share the server's GIL")
    p.add_argument("--client", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.client:
        return client_process(json.loads(args.client))

    import torch

    torch.set_num_threads(args.threads)
    from finevln.serve.client import encode_png
    from finevln.serve.server import make_server
    from finevln.serve.service import DEFAULT_BATCH_WINDOW_MS, PolicyService

    work = Path(args.work or REPO / "runs" / ("bench_serve_latency" + ("_tiny" if args.preset == "tiny" else "")))
    export = Path(args.export) if args.export else build_export(work, args.preset)
    window = DEFAULT_BATCH_WINDOW_MS if args.batch_window_ms is None else args.batch_window_ms
    deadline = time.monotonic() + args.time_limit
    service = PolicyService(export, max_sessions=max(16, args.load_sessions + 4), batch_window_ms=window)
    size = service.served.get("image_size") or {"width": 96, "height": 96}
    if args.data:
        root = Path(args.data)
    else:
        root = build_data(work / "data", int(size["width"]), "tiny" if int(size["width"]) <= 64 else "default")
    streams = episode_streams(root, bool(service.agent.detect_boxes), service.agent.dims.num_slots)

    # in process: the same JSON-decoded body (base64 PNG), no HTTP
    first = streams[0]
    sid = service.create({"instruction": first["instruction"],
                          "options": {"landmarks": first["landmarks"]} if first["landmarks"] else {}})["session_id"]
    inproc = []
    for k in range(args.steps):
        rgb, boxes = first["frames"][k % len(first["frames"])]
        body = {"rgb": encode_png(rgb), **({"boxes": boxes} if boxes is not None else {})}
        t = time.perf_counter()
        reply = service.step(sid, body)
        inproc.append(1e3 * (time.perf_counter() - t))
        if reply["stop"]:
            service.reset(sid)
    service.delete(sid)

    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = make_server(service, host="127.0.0.1", port=port)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.02)
    url = f"http://127.0.0.1:{port}"
    try:
        # the client encodes PNG too: time only the request, as in process (encode_png is outside both)
        clients = (root, bool(service.agent.detect_boxes), service.agent.dims.num_slots) \
            if args.clients == "process" else None
        runs = {"one": [], "four": [], "four_alone": []}
        per_round = max(1, args.steps // max(1, args.rounds))
        for _ in range(max(1, args.rounds)):  # the three runs take turns: load changes hit all alike
            runs["one"].append(run_sessions(url, 1, per_round, streams, deadline, clients))
            runs["four"].append(run_sessions(url, 4, per_round, streams, deadline, clients))
            batcher, service.batcher = service.batcher, None  # the same 4 sessions one step at a time
            runs["four_alone"].append(run_sessions(url, 4, per_round, streams, deadline, clients))
            service.batcher = batcher
        one, four, four_alone = (merge_runs(runs[k]) for k in ("one", "four", "four_alone"))
        load = run_sessions(url, args.load_sessions, args.load_steps, streams, deadline, clients)
    finally:
        server.should_exit = True
        thread.join(10)

    report(args, service, export, window, size, inproc, one, four, four_alone, load)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
