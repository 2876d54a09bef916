"""``finevln drive --server URL --data DIR --split val_unseen``: the embedded simulator plays the
robot against a running ``finevln serve``: it sends each frame over HTTP, executes the action
that comes back, and scores the episodes with the same VLN-CE metrics as ``finevln eval`` (the
numbers match an in-process eval of the same export on the same episodes)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from finevln.cli.numbers import LIMIT, positive_float, positive_int

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, help="e.g. http://127.0.0.1:8000")
    parser.add_argument("--data", required=True, help="data directory (finevln generate)")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--out", help="output directory (default: DATA/drive_<split>)")
    parser.add_argument("--limit", type=LIMIT, default=0,
                        help="only the first N >= 0 episodes (sorted by scene, id, as eval; 0 = all, the default)")
    parser.add_argument("--max-steps", type=positive_int, help="step limit per episode, >= 1 (default: the data's)")
    parser.add_argument("--success-distance", type=positive_float,
                        help="success threshold in metres, > 0 (default: the data's)")
    parser.add_argument("--token-file", help="bearer token file (or env FINEVLN_SERVE_TOKEN)")
    parser.add_argument("--no-progress", action="store_true")


def network_error(e: BaseException) -> bool:
    """An error of the connection to the server or of its answer (these name no file: the URL is added)."""
    import http.client
    import socket
    import ssl

    from finevln.serve.client import ServerError

    return isinstance(e, (ServerError, ConnectionError, TimeoutError, socket.gaierror, ssl.SSLError,
                          http.client.HTTPException))


def run(args: argparse.Namespace) -> int:
    from finevln.cli.eval import known_splits, metrics_table
    from finevln.core.errors import FinevlnError, one_line
    from finevln.eval.evaluator import EvalSettings
    from finevln.serve.drive import drive

    token = open(args.token_file).read().strip() if args.token_file else os.environ.get("FINEVLN_SERVE_TOKEN")
    if args.split not in known_splits(args.data):
        print(f"finevln drive: split {args.split!r} does not exist in {args.data}", file=sys.stderr)
        return 2
    out = Path(args.out or Path(args.data) / f"drive_{args.split}")
    try:
        summary = drive(args.server, args.data, args.split, out, token=token, limit=args.limit or None,
                        settings=EvalSettings(max_steps=args.max_steps, success_distance=args.success_distance),
                        progress=not args.no_progress)
    except Exception as e:
        if network_error(e):
            raise FinevlnError(f"{args.server}: {one_line(e)}") from e
        raise
    print(metrics_table([("remote", summary)]))
    print(f"\n{summary['requests']} steps over HTTP; server compute p50 {summary.get('server_total_ms_p50', 0):.2f} ms, "
          f"round trip p50 {summary.get('roundtrip_ms_p50', 0):.2f} ms; results: {out}")
    return 0
