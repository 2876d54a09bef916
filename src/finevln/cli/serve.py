"""``finevln serve DIR --host 127.0.0.1 --port 8000``: put an exported policy (``finevln
export``) behind a robot-facing HTTP API (FastAPI on uvicorn): sessions, one step per camera
frame, the action or waypoint back with a latency breakdown. JSON with base64 PNG/JPEG images;
nothing on the wire is unpickled. ``--token-file`` turns on bearer-token auth; ``--ssl-certfile``
and ``--ssl-keyfile`` serve HTTPS (uvicorn's TLS). See docs/deploy.md."""

from __future__ import annotations

import argparse
import os
import sys

from finevln.cli.numbers import PORT, non_negative_float, positive_float, positive_int

DEFAULT_BATCH_WINDOW_MS = 3.0  # finevln.serve.service's default (not imported here: the CLI loads fast)

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("export", help="an exported policy folder (finevln export RUN --out DIR)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=PORT, default=8000, help="TCP port, 1 to 65535 (default 8000)")
    parser.add_argument("--token-file", help="file holding the bearer token clients must send (or env FINEVLN_SERVE_TOKEN)")
    parser.add_argument("--max-sessions", type=positive_int, default=16, help="sessions open at once, >= 1 (default 16)")
    parser.add_argument("--idle-timeout", type=positive_float, default=300.0,
                        help="seconds before an idle session expires, > 0 (default 300)")
    parser.add_argument("--batch-window-ms", type=non_negative_float, default=DEFAULT_BATCH_WINDOW_MS,
                        help="steps of different sessions arriving within this many ms run as one forward, >= 0 "
                             f"(default {DEFAULT_BATCH_WINDOW_MS:g}; 0 = one step at a time; Qwen2.5-VL policies "
                             "always run one at a time)")
    parser.add_argument("--max-body-mb", type=positive_float, default=8.0,
                        help="largest request body accepted in MB, > 0 (default 8)")
    parser.add_argument("--detector-at-inference", action="store_true",
                        help="feed l_t with boxes (from the request, else the configured detector) even for a run "
                             "whose config feeds the learned no-box token at test time (the no-detector variant); by "
                             "default the run's config decides, which (as the compiled paper) detects at every "
                             "observation")
    parser.add_argument("--ssl-certfile", help="TLS certificate (PEM): serve HTTPS")
    parser.add_argument("--ssl-keyfile", help="TLS private key (PEM)")
    parser.add_argument("--model-dir", help="Qwen2.5-VL and NaVILA policies: the model directory it was trained with, where it "
                        "is on this machine (the export does not copy it; default: the path it records)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--log-level", default="info")


def run(args: argparse.Namespace) -> int:
    from finevln.serve.server import make_server
    from finevln.serve.service import PolicyService

    token = os.environ.get("FINEVLN_SERVE_TOKEN") or None
    if args.token_file:
        try:
            token = open(args.token_file).read().strip()
        except OSError as e:
            print(f"finevln serve: --token-file: {e}", file=sys.stderr)
            return 2
        if not token:
            print(f"finevln serve: {args.token_file} is empty", file=sys.stderr)
            return 2
    if bool(args.ssl_certfile) != bool(args.ssl_keyfile):
        print("finevln serve: give both --ssl-certfile and --ssl-keyfile", file=sys.stderr)
        return 2
    try:
        service = PolicyService(args.export, max_sessions=args.max_sessions, idle_timeout_s=args.idle_timeout,
                                detector_at_inference=args.detector_at_inference, device=args.device,
                                model_dir=args.model_dir, batch_window_ms=args.batch_window_ms)
    except (FileNotFoundError, ValueError) as e:
        print(f"finevln serve: {e}", file=sys.stderr)
        return 2
    if token is None and args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"finevln serve: warning: listening on {args.host} without a token; anyone who reaches it can drive "
              "the policy (--token-file)", file=sys.stderr)
    scheme = "https" if args.ssl_certfile else "http"
    info = service.info()
    print(f"serving {info['model']['name']} ({info['model']['backbone']}, {info['action_space']['kind']}) on "
          f"{scheme}://{args.host}:{args.port}/v1  auth: {'bearer token' if token else 'off'}", flush=True)
    make_server(service, host=args.host, port=args.port, token=token, max_body_bytes=int(args.max_body_mb * 2**20),
                ssl_certfile=args.ssl_certfile, ssl_keyfile=args.ssl_keyfile, log_level=args.log_level).run()
    return 0
