"""``finevln report RESULTS_DIR``: turn ``RESULTS_DIR/summary.json`` (rows written by
``finevln reproduce``) into ``report.md``: Markdown tables with mean and 95% confidence
interval over seeds, the paired FINE-minus-baseline difference per budget, the share of the
100 -> 70 SR loss that FINE recovers, and the budget curve (SR vs budget)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", nargs="+", help="results/<experiment> directories holding summary.json")
    parser.add_argument("--title", help="report title (default: the directory name)")


def run(args: argparse.Namespace) -> int:
    from finevln.core.config import ConfigError
    from finevln.core.io import read_json
    from finevln.eval.report import check_rows, write_report
    from finevln.runner.reproduce import load_spec

    for d in args.results:
        path = Path(d) / "summary.json"
        rows = check_rows(read_json(path), path)  # a missing, malformed or misshapen file: main's one line
        if not rows:
            print(f"finevln report: {path} has no rows yet", file=sys.stderr)
            return 2
        claims: tuple = ()
        title = args.title or Path(d).name
        folder = Path(d).resolve()
        if folder.parent.name == "results":  # results/<experiment> (not results/superseded/...): its claims
            try:
                spec = load_spec(folder.name)
                claims, title = spec.claims, args.title or spec.title
            except ConfigError:  # a results folder of no known experiment
                pass
        report = write_report(rows, d, title, claims=claims)
        print(report.read_text())
        print(f"\nwritten: {report}")
    return 0
