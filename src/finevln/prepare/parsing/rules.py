"""Offline rule- and lexicon-based landmark parser for English route instructions.

Why rules: no English tagger or parser model can be installed offline from a package
registry here (nltk's tagger data and spaCy's official models are downloaded from outside
PyPI; the spaCy model packages on PyPI are third-party re-uploads), so this is a small
chunker over hand-made word lists (``lexicon.py``). Its precision and recall on 120
hand-annotated R2R instructions are in docs/parsing.md (``scripts/eval_parser.py``).

The chunker scans the lower-cased tokens left to right and grows a noun phrase from:
a determiner (then any word may modify), known adjectives / noun modifiers, part words
followed by a head ("end table", not "end of the hall"), and landmark head nouns; it stops at
punctuation, prepositions, conjunctions, pronouns and route verbs. The phrase ends at the last
head noun of the run ("dining room table"). Then:

* order, direction and quantity words are dropped ("the third door on your right" -> "door");
* generic heads (room, area, wall, floor, ...) are kept only with a distinctive modifier
  ("dining room", "purple wall"; not "the next room", "the open area");
* heads too large or vague to box (house, building, way, side) are never kept;
* words that are verbs at a clause start and nouns inside a phrase ("Exit the bedroom" vs
  "the exit sign") count as nouns only inside a phrase;
* consecutive repeats of the same phrase are merged ("the fireplace. When you get to the
  fireplace" -> one "fireplace").
"""

from __future__ import annotations

import re

from finevln.prepare.parsing.lexicon import AMBIGUOUS, BREAK_WORDS, DETERMINERS, DROPPED_MODIFIERS, GENERIC_HEADS, GENERIC_MODIFIERS, MODIFIERS, NEVER_HEADS, PART_WORDS, is_head, normalize_phrase, singular, tokenize

_WORD = re.compile(r"[a-z0-9]")
_CLAUSE_OPENERS = frozenset("and then to please also or you we i they".split())


def _is_word(tok: str) -> bool:
    return bool(_WORD.match(tok))


def dedupe_consecutive(phrases: list[str]) -> list[str]:
    """Drop a phrase equal (after ``normalize_phrase``) to the one right before it."""
    out: list[str] = []
    for p in phrases:
        if not out or normalize_phrase(out[-1]) != normalize_phrase(p):
            out.append(p)
    return out


def _keep(words: list[str]) -> str | None:
    """The kept phrase of a chunk ending in its head noun, or None when it is not a landmark."""
    head = singular(words[-1])
    if head in NEVER_HEADS or words[-1] in NEVER_HEADS:
        return None
    kept = [w for w in words[:-1] if w not in DROPPED_MODIFIERS] + [words[-1]]
    if head in GENERIC_HEADS and not any(w not in GENERIC_MODIFIERS for w in kept[:-1]):
        return None
    return " ".join(kept)


def _unknown_noun(word: str) -> bool:
    """A word outside every list, taken as the head noun of a determiner phrase."""
    known = MODIFIERS | DROPPED_MODIFIERS | GENERIC_MODIFIERS | BREAK_WORDS | PART_WORDS | NEVER_HEADS
    return word not in known and singular(word) not in NEVER_HEADS and not word.endswith(("ing", "ly", "ed"))


class RuleBasedParser:
    """``rules``: concise landmark noun phrases in mention order, fully offline."""

    name = "rules"
    version = "rules-v1"

    def parse(self, instruction: str, episode=None) -> list[str]:
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a string, got {type(instruction).__name__}")
        toks = tokenize(instruction)
        n = len(toks)
        phrases: list[str] = []
        i = 0
        clause_start = True
        while i < n:
            tok = toks[i]
            if not _is_word(tok):
                clause_start = tok in ".,;:!?()"
                i += 1
                continue
            nxt_tok = toks[i + 1] if i + 1 < n else ""
            # "that" is a determiner before a noun ("that door"), a relative pronoun otherwise
            has_det = tok in DETERMINERS and (tok != "that" or is_head(nxt_tok) or nxt_tok in MODIFIERS)
            if tok in DETERMINERS and not has_det:
                clause_start = True
                i += 1
                continue
            j = i + 1 if has_det else i
            run: list[str] = []
            while j < n:
                w = toks[j]
                nxt = toks[j + 1] if j + 1 < n else ""
                if not _is_word(w) or w in DETERMINERS:
                    break
                opening = not run and not has_det
                if w in AMBIGUOUS and opening and clause_start:
                    break  # a verb at the start of a clause: "Exit the bedroom", "Step into"
                if (w in PART_WORDS or singular(w) in PART_WORDS) and not is_head(w):
                    if nxt == "of" or not (is_head(nxt) or nxt in MODIFIERS):
                        break  # "the top of the stairs" -> the phrase is "stairs"
                    run.append(w)
                elif w in PART_WORDS and nxt == "of":
                    break  # "the head of the bed", "the front of the room"
                elif is_head(w):
                    run.append(w)
                elif w in MODIFIERS or w in DROPPED_MODIFIERS or w in GENERIC_MODIFIERS:
                    if w in BREAK_WORDS and not run and not has_det:
                        break  # "turn right", "go left": directions, not modifiers
                    run.append(w)
                elif w in BREAK_WORDS:
                    break
                elif has_det or run:
                    run.append(w)  # an unknown word inside a phrase: "the cheetah painting"
                else:
                    break
                j += 1
            heads = [k for k, w in enumerate(run) if is_head(w) and not (k == 0 and w in PART_WORDS and len(run) > 1)]
            if not heads and has_det and run and _unknown_noun(run[-1]):
                heads = [len(run) - 1]  # "the pelt on the floor": an unknown noun ends the phrase
            if heads:
                last = heads[-1]
                phrase = _keep(run[: last + 1])
                if phrase:
                    phrases.append(phrase)
                consumed = (1 if has_det else 0) + last + 1
            else:
                consumed = max(j - i, 1)
            clause_start = toks[i + consumed - 1] in _CLAUSE_OPENERS
            i += consumed
        return dedupe_consecutive(phrases)
