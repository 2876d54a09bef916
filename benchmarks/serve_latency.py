"""Latency and load of ``finevln serve`` over loopback (127.0.0.1).

Per-step server compute (decode + vision tower + policy, as the server reports it; the wait for
the model lock under concurrency is in the end-to-end time only) and
end-to-end round trips through the stdlib client, with 1 and 4 concurrent sessions; the HTTP
overhead over calling ``PolicyService.step`` in process with the same request body; a bounded
load test (``--load-sessions`` x ``--load-steps``, stopped at ``--time-limit`` seconds) with its
error count and p99. Prints a Markdown table, then one JSON line.

    python benchmarks/serve_latency.py --export DIR [--steps 100] [--load-sessions 8 --load-steps 200]
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np


def pct(xs, q):
    return float(np.percentile(xs, q)) if xs else float("nan")


def run_sessions(url, n_sessions, steps, frames, deadline, instruction="Walk to the red chair and stop."):
    from finevln.serve.client import PolicyClient, ServerError

    results = [{"rt": [], "server": [], "http": [], "errors": 0, "steps": 0} for _ in range(n_sessions)]

    def worker(i):
        r = results[i]
        with PolicyClient(url) as c:
            try:
                sid = c.create_session(instruction)["session_id"]
            except (ServerError, OSError):
                r["errors"] += 1
                return
            for k in range(steps):
                if time.monotonic() > deadline:
                    break
                try:
                    reply = c.step(sid, frames[(i + k) % len(frames)])
                    r["rt"].append(c.last_roundtrip_ms)
                    lat = reply["latency_ms"]  # compute: decode + vision tower + policy (not the wait for the model lock)
                    r["server"].append(lat["decode"] + lat["vision"] + lat["policy"])
                    r["http"].append(c.last_roundtrip_ms - lat["server_total"])  # same request: no CPU-load drift
                    r["steps"] += 1
                    if reply["stop"]:
                        c.reset(sid)
                except (ServerError, OSError):
                    r["errors"] += 1
            try:
                c.delete(sid)
            except (ServerError, OSError):
                r["errors"] += 1

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(n_sessions)]
    started = time.perf_counter()
    [t.start() for t in threads]
    [t.join() for t in threads]
    wall = time.perf_counter() - started
    merged = {k: sum((r[k] for r in results), []) for k in ("rt", "server", "http")}
    return {**merged, "errors": sum(r["errors"] for r in results), "steps": sum(r["steps"] for r in results),
            "wall_s": wall}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--export", required=True)
    p.add_argument("--steps", type=int, default=100, help="steps per session in the 1- and 4-session runs")
    p.add_argument("--load-sessions", type=int, default=8)
    p.add_argument("--load-steps", type=int, default=200)
    p.add_argument("--time-limit", type=float, default=300.0, help="seconds for the whole benchmark")
    p.add_argument("--threads", type=int, default=1, help="torch threads in the server")
    args = p.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from finevln.serve.client import encode_png
    from finevln.serve.server import make_server
    from finevln.serve.service import PolicyService

    deadline = time.monotonic() + args.time_limit
    service = PolicyService(args.export, max_sessions=max(16, args.load_sessions + 4))
    size = service.served.get("image_size") or {"width": 96, "height": 96}
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (size["height"], size["width"], 3), dtype=np.uint8) for _ in range(16)]

    # in process: the same JSON-decoded body (base64 PNG), no HTTP
    sid = service.create({"instruction": "Walk to the red chair and stop."})["session_id"]
    inproc = []
    for k in range(args.steps):
        body = {"rgb": encode_png(frames[k % len(frames)])}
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
        one = run_sessions(url, 1, args.steps, frames, deadline)
        four = run_sessions(url, 4, args.steps, frames, deadline)
        load = run_sessions(url, args.load_sessions, args.load_steps, frames, deadline)
    finally:
        server.should_exit = True
        thread.join(10)

    # per request, round trip minus the server's own time for it (JSON + HTTP + client + loopback);
    # the difference of two p50s taken at different moments drifts with the load on a shared CPU
    overhead = pct(one["http"], 50)
    overhead_diff = pct(one["rt"], 50) - pct(inproc, 50)
    rows = [("in process (PolicyService.step)", 1, inproc, None, 0),
            ("HTTP, 1 session", 1, one["rt"], one["server"], one["errors"]),
            ("HTTP, 4 concurrent sessions", 4, four["rt"], four["server"], four["errors"]),
            (f"load: {args.load_sessions} sessions x {args.load_steps} steps", args.load_sessions, load["rt"],
             load["server"], load["errors"])]
    print(f"finevln serve latency ({service.served['model']['backbone']}, {service.served['model']['parameters']:,} "
          f"inference parameters, {size['width']}x{size['height']} PNG frames, torch threads {args.threads}, loopback)\n")
    print("| run | sessions | steps | end-to-end p50 (ms) | p95 | p99 | server compute p50 (ms) | p95 | errors |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, n, rt, srv, err in rows:
        s = srv if srv is not None else rt
        print(f"| {name} | {n} | {len(rt)} | {pct(rt, 50):.2f} | {pct(rt, 95):.2f} | {pct(rt, 99):.2f} | "
              f"{pct(s, 50):.2f} | {pct(s, 95):.2f} | {err} |")
    print(f"\nHTTP overhead over in process, p50 per request (round trip - server time): {overhead:.2f} ms "
          f"(difference of the p50s: {overhead_diff:.2f} ms); load throughput "
          f"{load['steps'] / max(load['wall_s'], 1e-9):.1f} steps/s\n")
    print(json.dumps({
        "http_overhead_ms_p50": round(overhead, 3), "http_overhead_ms_p50_diff": round(overhead_diff, 3), "inprocess_ms_p50": round(pct(inproc, 50), 3),
        "e2e_ms_p50_1": round(pct(one["rt"], 50), 3), "e2e_ms_p95_1": round(pct(one["rt"], 95), 3),
        "server_ms_p50_1": round(pct(one["server"], 50), 3), "server_ms_p95_1": round(pct(one["server"], 95), 3),
        "e2e_ms_p50_4": round(pct(four["rt"], 50), 3), "e2e_ms_p95_4": round(pct(four["rt"], 95), 3),
        "server_ms_p50_4": round(pct(four["server"], 50), 3), "server_ms_p95_4": round(pct(four["server"], 95), 3),
        "load_sessions": args.load_sessions, "load_steps": load["steps"], "load_errors": load["errors"],
        "load_ms_p99": round(pct(load["rt"], 99), 3), "load_steps_per_s": round(load["steps"] / max(load["wall_s"], 1e-9), 1),
        "parameters": service.served["model"]["parameters"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
