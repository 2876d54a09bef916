import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from finevln.core.config import ConfigError, from_dict
from finevln.core.episodes import Episode
from finevln.prepare.parsing import PARSERS, CachedParser, GroundTruthParser, LandmarkParser, LLMParser, LLMParserError, ParseCache, ParserConfig, RuleBasedParser, build_parser, head_noun, normalize_phrase
from finevln.prepare.parsing.llm import PROMPT_VERSION, chat_completions_url, parse_answer
from finevln.prepare.parsing.metrics import match_in_order, score_parser

GOLD = Path(__file__).with_name("r2r_landmarks.jsonl")


def episode(names=("red box", "office chair")):
    return Episode("ep7", "t7", "house_3", "train", "Go to the red box.", (0, 0, 0), 0.0, (1, 0, 1), 1.0,
                   ((0, 0, 0), (1, 0, 1)), 1.4, landmark_ids=(3, 5), landmark_names=tuple(names))  # fmt: skip


# ---------------------------------------------------------------- rules


@pytest.mark.parametrize(
    "text, expected",
    [
        ("Walk past the piano to the oval door opening, walk straight ahead to the bathtub",
         ["piano", "oval door opening", "bathtub"]),
        ("Exit the bedroom and go to the top of the stairs.", ["bedroom", "stairs"]),
        ("Walk through the dining room and the next room, then stop at the third door on your right.",
         ["dining room", "door"]),
        ("Turn left at the kitchen table and chairs. Wait by the exit sign.", ["kitchen table", "chairs", "exit sign"]),
        ("Walk to the fireplace. When you get to the fireplace turn right.", ["fireplace"]),
        ("Go to the red box, then walk past the first-aid kit and the blue ball to the office chair.",
         ["red box", "first-aid kit", "blue ball", "office chair"]),
        ("Turn around and walk forward.", []),
        ("", []),
    ],
)
def test_rules_parser_examples(text, expected):
    assert RuleBasedParser().parse(text) == expected


def test_rules_parser_scores_on_the_annotation():
    rows = [json.loads(line) for line in GOLD.read_text().splitlines()]
    assert len(rows) >= 100 and {r["split"] for r in rows} == {"dev", "heldout"}
    parser = RuleBasedParser()
    held = [r for r in rows if r["split"] == "heldout"]
    s = score_parser([parser.parse(r["instruction"]) for r in held], [r["landmarks"] for r in held])
    # the figures in docs/parsing.md; a regression below these is a real change of behaviour
    assert s.precision > 0.9 and s.recall > 0.9 and s.order_accuracy > 0.95


def test_normalisation_and_metrics():
    assert normalize_phrase("The Red Boxes") == "red box"
    assert head_noun("the dining room table") == "table" and head_noun("wooden stairs") == "stair"
    assert match_in_order(["door", "sink", "door"], ["door", "hallway", "door"]) == [(0, 0), (2, 2)]
    s = score_parser([["sink", "door"], []], [["door", "sink", "tub"], []])
    assert s.precision == 1.0 and s.recall == pytest.approx(2 / 3)
    assert s.order_accuracy == 0.0 and s.sequence_accuracy == 0.5
    with pytest.raises(ValueError):
        score_parser([[]], [])


# ---------------------------------------------------------------- gt, table, cache


def test_gt_parser_and_table():
    gt = GroundTruthParser()
    assert isinstance(gt, LandmarkParser) and isinstance(RuleBasedParser(), LandmarkParser)
    assert gt.parse("ignored", episode()) == ["red box", "office chair"]
    assert gt.parse("x", episode(())) == []
    with pytest.raises(ValueError, match="pass episode="):
        gt.parse("Go to the red box.")
    assert set(PARSERS) == {"rules", "llm", "gt"}
    with pytest.raises(ConfigError, match="known parsers: gt, llm, rules"):
        from_dict(ParserConfig, {"name": "spacy"}, "parser")
    with pytest.raises(ConfigError, match="parser.name: llm needs parser.url"):
        from_dict(ParserConfig, {"name": "llm"}, "parser")
    assert isinstance(build_parser(ParserConfig(name="gt")), GroundTruthParser)


def test_cache_round_trip_and_torn_line(tmp_path):
    path = tmp_path / "parses.jsonl"
    parser = build_parser(ParserConfig(name="rules", cache=str(path)))
    assert isinstance(parser, CachedParser)
    first = parser.parse("Walk to the piano and stop by the bathtub.")
    assert parser.parse("Walk to the piano and stop by the bathtub.") == first and parser.hits == 1
    with open(path, "ab") as f:
        f.write(b'{"key": "torn')  # a crash mid-write
    reopened = CachedParser(RuleBasedParser(), path)
    assert reopened.cache.corrupt_lines == 1 and len(reopened.cache) == 1
    reopened.parse("Go up the stairs.")
    again = ParseCache(path)
    assert len(again) == 2 and again.corrupt_lines == 1
    assert again.get("Go  up the stairs.", "rules", RuleBasedParser.version) == ["stairs"]  # whitespace-insensitive
    assert again.get("Go up the stairs.", "rules", "rules-v0") is None  # the version is in the key


# ---------------------------------------------------------------- llm against a local server


class _Handler(BaseHTTPRequestHandler):
    mode = "good"
    calls = 0
    bodies: list = []

    def log_message(self, *args):
        pass

    def do_POST(self):
        type(self).calls += 1
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).bodies.append(body)
        mode = self.mode
        if mode == "flaky":
            mode = "error" if type(self).calls == 1 else "good"
        if mode == "slow":
            time.sleep(0.6)
            mode = "good"
        if mode == "error":
            self.send_response(500)
            self.end_headers()
            return
        content = {
            "good": '["piano", "oval door opening", "bathtub"]',
            "fenced": '```json\n["piano", "bathtub"]\n```',
            "garbage": "Sure! The landmarks are the piano and the bathtub.",
            "bad_items": '["piano", ""]',
        }[mode]
        data = json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client timed out and hung up (the slow-server test)


@pytest.fixture()
def server():
    _Handler.mode, _Handler.calls, _Handler.bodies = "good", 0, []
    srv = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def llm(url, **kw):
    kw.setdefault("retries", 1)
    kw.setdefault("backoff_s", 0.01)
    kw.setdefault("timeout_s", 2.0)
    return LLMParser(url, "tiny-model", **kw)


def test_llm_good_and_fenced_answers(server):
    p = llm(server)
    assert p.parse("Walk past the piano to the oval door opening, then to the bathtub.") == [
        "piano", "oval door opening", "bathtub"]  # fmt: skip
    body = _Handler.bodies[-1]
    assert body["model"] == "tiny-model" and body["temperature"] == 0
    assert "mention" in body["messages"][1]["content"] and "oval door opening" in body["messages"][1]["content"]
    _Handler.mode = "fenced"
    assert p.parse("x") == ["piano", "bathtub"]
    assert p.version.startswith(PROMPT_VERSION) and p.version.endswith("@tiny-model")


def test_llm_retries_then_succeeds(server):
    _Handler.mode = "flaky"
    assert llm(server, retries=2).parse("x") == ["piano", "oval door opening", "bathtub"]
    assert _Handler.calls == 2


def test_llm_garbage_raises_or_skips(server, tmp_path):
    _Handler.mode = "garbage"
    with pytest.raises(LLMParserError, match=r"127\.0\.0\.1.*not JSON"):
        llm(server).parse("x")
    assert _Handler.calls == 2  # one try plus one retry
    skipper = llm(server, on_failure="skip", retries=0)
    cached = CachedParser(skipper, tmp_path / "c.jsonl")
    assert cached.parse("x") == [] and skipper.skipped["invalid_answer"] == 1
    assert len(ParseCache(tmp_path / "c.jsonl")) == 0  # failures are not cached
    _Handler.mode = "bad_items"
    with pytest.raises(LLMParserError, match="item 1"):
        llm(server, retries=0).parse("x")


def test_llm_server_down_and_slow_server(server):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(LLMParserError, match=rf"127\.0\.0\.1:{port}.*unreachable"):
        llm(f"http://127.0.0.1:{port}").parse("x")
    _Handler.mode = "slow"
    t0 = time.monotonic()
    with pytest.raises(LLMParserError, match="no answer within 0.2 s"):
        llm(server, timeout_s=0.2, retries=0).parse("x")
    assert time.monotonic() - t0 < 0.6


def test_llm_answer_validation_and_url():
    assert parse_answer('{"landmarks": ["stairs", " the  red box "]}') == ["stairs", "the red box"]
    assert parse_answer("[]") == []
    for bad in ("", "{}", '"stairs"', "[1, 2]", "[null]"):
        with pytest.raises(ValueError):
            parse_answer(bad)
    assert chat_completions_url("http://h:1") == "http://h:1/v1/chat/completions"
    assert chat_completions_url("http://h:1/v1/") == "http://h:1/v1/chat/completions"
    assert chat_completions_url("http://h:1/v1/chat/completions") == "http://h:1/v1/chat/completions"
