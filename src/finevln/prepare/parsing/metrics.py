"""Parser evaluation against hand-written gold lists (``scripts/eval_parser.py``).

Matching rule: a predicted phrase matches a gold phrase when their head nouns agree
(``head_noun``: last word, singular, lower case: "the wooden stairs" ~ "stairs"); the
stricter *exact* rule compares whole phrases after ``normalize_phrase``. Predictions are
matched in mention order, each to the first gold phrase not yet matched, so repeated
landmarks ("door ... door") pair up in order.

* precision = matched predictions / predictions, recall = matched gold / gold (micro-averaged
  over all instructions), F1 their harmonic mean;
* order accuracy = among all pairs of matches (a, b) with a predicted before b, the share
  whose gold phrases are in the same order (1.0 when nothing can be out of order);
* sequence accuracy = share of instructions whose predicted head-noun sequence equals the
  gold one exactly (landmarks, count and order).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Sequence

from finevln.prepare.parsing.lexicon import head_noun, normalize_phrase


def match_in_order(pred: Sequence[str], gold: Sequence[str], key: Callable[[str], str] = head_noun) -> list[tuple[int, int]]:
    """(pred index, gold index) pairs: each prediction to the first unmatched equal-key gold."""
    gold_keys = [key(g) for g in gold]
    used = [False] * len(gold)
    pairs = []
    for pi, p in enumerate(pred):
        k = key(p)
        for gi, gk in enumerate(gold_keys):
            if not used[gi] and gk == k:
                used[gi] = True
                pairs.append((pi, gi))
                break
    return pairs


@dataclass(frozen=True)
class ParserScores:
    instructions: int
    predicted: int
    gold: int
    precision: float
    recall: float
    f1: float
    exact_precision: float
    exact_recall: float
    order_accuracy: float
    sequence_accuracy: float

    def as_dict(self) -> dict:
        return asdict(self)


def _ratio(a: int, b: int, empty: float) -> float:
    return a / b if b else empty


def score_parser(preds: Sequence[Sequence[str]], golds: Sequence[Sequence[str]]) -> ParserScores:
    if len(preds) != len(golds):
        raise ValueError(f"{len(preds)} predictions for {len(golds)} gold lists")
    n_pred = n_gold = n_match = n_exact = 0
    ordered = pairs_total = 0
    sequences = 0
    for pred, gold in zip(preds, golds):
        n_pred += len(pred)
        n_gold += len(gold)
        pairs = match_in_order(pred, gold)
        n_match += len(pairs)
        n_exact += len(match_in_order(pred, gold, normalize_phrase))
        for a in range(len(pairs)):
            for b in range(a + 1, len(pairs)):
                pairs_total += 1
                ordered += pairs[a][1] < pairs[b][1]
        sequences += [head_noun(p) for p in pred] == [head_noun(g) for g in gold]
    precision = _ratio(n_match, n_pred, 1.0)
    recall = _ratio(n_match, n_gold, 1.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return ParserScores(
        instructions=len(golds),
        predicted=n_pred,
        gold=n_gold,
        precision=precision,
        recall=recall,
        f1=f1,
        exact_precision=_ratio(n_exact, n_pred, 1.0),
        exact_recall=_ratio(n_exact, n_gold, 1.0),
        order_accuracy=_ratio(ordered, pairs_total, 1.0),
        sequence_accuracy=_ratio(sequences, len(golds), 1.0),
    )
