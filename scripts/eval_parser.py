"""Evaluate a landmark parser on the hand-annotated R2R instructions.

    python scripts/eval_parser.py [--gold tests/data/r2r_landmarks.jsonl] [--parser rules]
                                  [--url http://127.0.0.1:8000 --model NAME] [--show-errors 10]

Prints a Markdown table, then one JSON line. The matching rule (head-noun match, in mention
order) and the order metrics are documented in ``finevln.prepare.parsing.metrics``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from finevln.prepare.parsing import ParserConfig, build_parser
from finevln.prepare.parsing.metrics import match_in_order, score_parser

DEFAULT_GOLD = Path(__file__).resolve().parents[1] / "tests" / "data" / "r2r_landmarks.jsonl"


def load_gold(path: Path) -> list[dict]:
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not isinstance(row["instruction"], str) or not isinstance(row["landmarks"], list):
                raise ValueError("instruction must be a string and landmarks a list")
        except (ValueError, KeyError, TypeError) as e:
            raise SystemExit(f"{path}:{n}: bad annotation row ({e})") from None
        rows.append(row)
    if not rows:
        raise SystemExit(f"{path}: no annotation rows")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gold", type=Path, default=DEFAULT_GOLD)
    ap.add_argument("--parser", default="rules", help="rules | llm (gt needs episodes, not text)")
    ap.add_argument("--url", default=None, help="llm: OpenAI-compatible server")
    ap.add_argument("--model", default=None, help="llm: model name")
    ap.add_argument("--cache", default=None, help="JSON-lines parse cache")
    ap.add_argument("--split", default="all", help="dev | heldout | all (annotation rows carry a split)")
    ap.add_argument("--show-errors", type=int, default=0, help="print this many mismatched instructions")
    args = ap.parse_args(argv)

    rows = load_gold(args.gold)
    if args.split != "all":
        rows = [r for r in rows if r.get("split") == args.split]
        if not rows:
            raise SystemExit(f"{args.gold}: no rows with split {args.split!r}")
    parser = build_parser(ParserConfig(name=args.parser, url=args.url, model=args.model, cache=args.cache))
    preds = [parser.parse(r["instruction"]) for r in rows]
    golds = [r["landmarks"] for r in rows]
    s = score_parser(preds, golds)

    shown = 0
    for row, pred, gold in zip(rows, preds, golds):
        if shown >= args.show_errors:
            break
        if len(match_in_order(pred, gold)) != len(pred) or len(pred) != len(gold):
            shown += 1
            print(f"- {row['instruction'].strip()}\n  gold: {gold}\n  pred: {pred}", file=sys.stderr)

    print(f"Landmark parser `{parser.name}` ({parser.version}) on {s.instructions} annotated R2R instructions"
          f" (split: {args.split})\n")
    print("| metric | value |")
    print("| --- | --- |")
    print(f"| gold landmarks / predicted | {s.gold} / {s.predicted} |")
    print(f"| precision (head-noun match) | {s.precision:.3f} |")
    print(f"| recall (head-noun match) | {s.recall:.3f} |")
    print(f"| F1 (head-noun match) | {s.f1:.3f} |")
    print(f"| precision / recall (exact phrase) | {s.exact_precision:.3f} / {s.exact_recall:.3f} |")
    print(f"| order accuracy (matched pairs in gold order) | {s.order_accuracy:.3f} |")
    print(f"| sequence accuracy (whole list exact, head nouns) | {s.sequence_accuracy:.3f} |")
    print()
    print(json.dumps({"parser": parser.name, "version": parser.version, "split": args.split, **s.as_dict()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
