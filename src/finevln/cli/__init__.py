"""The ``finevln`` command. One explicit table, name -> module; each module defines
``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only
when their command runs, so ``finevln --help`` stays fast."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

from finevln.core.errors import expected_error, one_line

COMMANDS: dict[str, str] = {
    "demo": "finevln.cli.demo",
    "generate": "finevln.cli.generate",
    "collect": "finevln.cli.collect",
    "show": "finevln.cli.show",
    "pretrain-vision": "finevln.cli.pretrain_vision",
    "pretrain-vlm": "finevln.cli.pretrain_vlm",
    "train-world-model": "finevln.cli.train_world_model",
    "prepare": "finevln.cli.prepare",
    "train": "finevln.cli.train",
    "eval": "finevln.cli.eval",
    "diagnose": "finevln.cli.diagnose",
    "reproduce": "finevln.cli.reproduce",
    "report": "finevln.cli.report",
    "export": "finevln.cli.export",
    "serve": "finevln.cli.serve",
    "drive": "finevln.cli.drive",
}

SUMMARIES: dict[str, str] = {
    "demo": "run the whole chain on the embedded benchmark: data, vision tower, targets, baseline vs FINE, table and plots",
    "generate": "generate procedural MiniWorld houses, episodes and expert demonstrations",
    "collect": "collect expert demonstrations in Habitat (R2R-CE / RxR-CE) in the same layout",
    "show": "draw one episode: first-person frames with landmark boxes and a top-down map",
    "pretrain-vision": "pretrain the frozen vision tower on random views of the training houses",
    "pretrain-vlm": "pretrain the embedded backbone's VLM on grounding questions about the training houses",
    "train-world-model": "train the learned world model (action-conditioned video model) on one budget's demonstrations",
    "prepare": "turn demonstrations into a prepared store of future supervision",
    "train": "train a policy (baseline or FINE) from a YAML config; works under torchrun",
    "eval": "evaluate a checkpoint on a split with the VLN-CE metrics",
    "diagnose": "say why a trained policy fails: action confusion, instruction / view / history reliance, stop floor, probe",
    "reproduce": "run the experiments behind one of the paper's tables",
    "report": "turn runs into Markdown tables with confidence intervals and plots",
    "export": "write a self-contained deployable folder of a trained run (weights, config, parses, tower, manifest)",
    "serve": "serve an exported policy to robots over HTTP (sessions, step, reset; FastAPI + uvicorn)",
    "drive": "let the embedded simulator play the robot against a running `finevln serve`",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="finevln",
        description="FINE: Future-Informed Navigation Encoding for vision-language navigation.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        sub.add_parser(name, help=SUMMARIES[name], add_help=False)
    return parser


def command_parser(name: str, module=None) -> argparse.ArgumentParser:
    """The argument parser of one command (what ``finevln NAME ...`` parses with)."""
    module = module or importlib.import_module(COMMANDS[name])
    sub = argparse.ArgumentParser(prog=f"finevln {name}", description=getattr(module, "HELP", SUMMARIES[name]))
    module.add_arguments(sub)
    sub.add_argument("--debug", action="store_true", help="show the traceback of an error (or set FINEVLN_DEBUG=1)")
    return sub


def debug_enabled(argv: list[str]) -> bool:
    return "--debug" in argv or os.environ.get("FINEVLN_DEBUG", "") not in ("", "0")


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a command. Expected errors (``expected_error``) print one line, ``finevln
    COMMAND: <message>``, and exit 2; ``--debug`` (anywhere on the line) or ``FINEVLN_DEBUG=1``
    shows their traceback too."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_enabled(argv)
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0
    name = argv[0]
    if name not in COMMANDS:
        parser.error(f"unknown command {name!r}; known commands: {', '.join(COMMANDS)}")
    try:
        module = importlib.import_module(COMMANDS[name])
    except ModuleNotFoundError as e:
        if e.name == COMMANDS[name]:
            print(f"finevln {name}: not available in this version", file=sys.stderr)
            return 2
        raise
    args = command_parser(name, module).parse_intermixed_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted; finished work is kept, rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as e:
        if not expected_error(e):
            raise
        if debug:
            traceback.print_exc()
        print(f"finevln {name}: {one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
