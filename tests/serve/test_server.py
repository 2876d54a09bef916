"""A real ``finevln serve`` on 127.0.0.1 (a free port): session lifecycle, concurrent sessions
that must not mix, auth on and off, idle expiry, and bad input answered with a 4xx JSON error
that names the problem while the server and the other sessions carry on."""

import base64
import http.client
import json
import threading
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from finevln.serve.client import PolicyClient, ServerError, encode_png
from serve_helpers import blank_png

FRAME = (64, 64, 3)


def frames(seed, n):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, FRAME, dtype=np.uint8) for _ in range(n)]


def raw_response(url_port, method, path, body=b"", headers=None):
    """(status, headers with lower-case names, the JSON body)."""
    conn = http.client.HTTPConnection("127.0.0.1", url_port, timeout=10)
    conn.request(method, path, body=body, headers=headers or {})
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    return resp.status, {k.lower(): v for k, v in resp.getheaders()}, json.loads(data)


def raw(url_port, method, path, body=b"", headers=None):
    status, _headers, payload = raw_response(url_port, method, path, body, headers)
    return status, payload


def test_lifecycle(start_server):
    srv = start_server()
    c = PolicyClient(srv.url)
    assert c.health()["status"] == "ok"
    info = c.info()
    assert info["action_space"]["kind"] == "discrete" and info["image_size"] == {"width": 64, "height": 64}
    assert info["finevln_version"] and info["model"]["backbone"] == "discrete"
    created = c.create_session("Walk to the red chair and stop.", intrinsics=info["intrinsics"])
    sid = created["session_id"]
    assert created["landmarks"] and created["warnings"] == []
    for i, rgb in enumerate(frames(0, 3)):
        reply = c.step(sid, rgb, depth_m=np.full(FRAME[:2], 1.5, np.float32), image_format="jpeg" if i else "png")
        assert reply["step"] == i + 1 and reply["action"]["name"] in info["action_space"]["actions"]
        assert set(reply["latency_ms"]) == {"decode", "queue", "vision", "policy", "server_total"}
    assert c.reset(sid)["session_id"] == sid
    assert c.step(sid, frames(1, 1)[0])["step"] == 1  # the episode restarted
    assert c.health()["sessions"] == 1
    assert c.delete(sid)["deleted"]
    with pytest.raises(ServerError) as e:
        c.step(sid, frames(1, 1)[0])
    assert e.value.status == 404 and e.value.code == "unknown_session"
    assert c.health()["sessions"] == 0
    k = info["intrinsics"]
    warned = c.create_session("go", intrinsics=[[k[0][0] * 2, 0, 32], [0, k[1][1] * 2, 32], [0, 0, 1]])
    assert c.create_session("go", intrinsics={"fx": 83.1, "fy": 83.1, "cx": 48, "cy": 48})["warnings"] == []
    assert "field of view" in warned["warnings"][0]


def test_concurrent_sessions_do_not_mix(start_server, tiny_export):
    """Two clients step two sessions at once; each reply and each session's frame history equals
    what one in-process agent gives on that session's frames alone."""
    from finevln.eval.agent import PolicyAgent

    srv = start_server()
    instructions = ["Walk to the red chair and stop.", "Go past the blue table, then stop at the plant."]
    streams = [frames(10, 12), frames(20, 12)]
    replies, sids = [[], []], [None, None]

    def run(i):
        with PolicyClient(srv.url) as c:
            sids[i] = c.create_session(instructions[i])["session_id"]
            for rgb in streams[i]:
                replies[i].append(c.step(sids[i], rgb)["action"]["id"])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    [t.start() for t in threads]
    [t.join(60) for t in threads]
    assert all(len(r) == 12 for r in replies)
    ref = PolicyAgent.from_checkpoint(tiny_export[2])
    for i in range(2):
        session = srv.service.sessions.get(sids[i])
        ref.reset(SimpleNamespace(instruction=instructions[i], landmark_ids=()), landmark_phrases=session.landmarks)
        expected = [ref.act(SimpleNamespace(rgb=rgb)) for rgb in streams[i]]
        assert replies[i] == expected
        import torch

        # f_enc may have run over both sessions' frames in one batch (the batching window): equal
        # to the frame alone within float tolerance, not bit for bit
        assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(session.agent.history, ref.history))
        assert torch.equal(session.agent.landmark_text, ref.landmark_text)


def test_auth_on_and_off(start_server):
    open_srv = start_server()
    assert PolicyClient(open_srv.url).info()["model"]
    srv = start_server(token="s3cret")
    assert PolicyClient(srv.url).health()["status"] == "ok"  # liveness needs no token
    for token, why in ((None, "missing"), ("wrong", "wrong bearer token")):
        with pytest.raises(ServerError) as e:
            PolicyClient(srv.url, token=token).create_session("go")
        assert e.value.status == 401 and why in e.value.message
    c = PolicyClient(srv.url, token="s3cret")
    sid = c.create_session("go to the chair")["session_id"]
    assert c.step(sid, frames(0, 1)[0])["step"] == 1
    with pytest.raises(ServerError) as e:
        PolicyClient(srv.url, token="wrong").step(sid, frames(0, 1)[0])
    assert e.value.status == 401


def test_idle_sessions_expire(start_server):
    now = [0.0]
    srv = start_server(idle_timeout_s=30, clock=lambda: now[0])
    c = PolicyClient(srv.url)
    old = c.create_session("go to the chair")["session_id"]
    kept = c.create_session("go to the table")["session_id"]
    now[0] = 20.0
    c.step(kept, frames(0, 1)[0])  # used: its idle clock restarts
    now[0] = 40.0
    with pytest.raises(ServerError) as e:
        c.step(old, frames(0, 1)[0])
    assert e.value.status == 404 and e.value.code == "session_expired" and "30 s idle" in e.value.message
    assert c.step(kept, frames(0, 1)[0])["step"] == 2
    assert c.health()["sessions"] == 1


def test_bad_input_is_a_4xx_json_error_and_the_server_carries_on(start_server):
    srv = start_server(token="t", max_sessions=2, max_body_bytes=200_000)
    c = PolicyClient(srv.url, token="t")
    good = c.create_session("Walk to the red chair and stop.")["session_id"]
    c.step(good, frames(0, 1)[0])
    auth = {"Authorization": "Bearer t", "Content-Type": "application/json"}
    png = base64.b64encode(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20).decode()
    small = encode_png(np.zeros((32, 48, 3), np.uint8))
    step = f"/v1/sessions/{good}/step"
    cases = [
        ("POST", step, json.dumps({"rgb": png}), 422, "bad_image", "not a readable PNG or JPEG"),
        ("POST", step, json.dumps({"rgb": "%%%not base64"}), 422, "bad_image", "not valid base64"),
        ("POST", step, json.dumps({"rgb": small}), 422, "wrong_image_size", "48x32"),
        ("POST", step, json.dumps({"depth": small}), 422, "missing_field", "'rgb'"),
        ("POST", step, json.dumps({"rgb": 5}), 422, "bad_field", "'rgb' must be str"),
        ("POST", "/v1/sessions", json.dumps({"options": {}}), 422, "missing_field", "'instruction'"),
        ("POST", "/v1/sessions", json.dumps({"instruction": "go", "intrinsics": [1, 2]}), 422, "bad_field", "3x3"),
        ("POST", "/v1/sessions", json.dumps({"instruction": "go", "options": {"x": 1}}), 422, "bad_field", "unknown option"),
        ("POST", "/v1/sessions", json.dumps([1, 2]), 422, "bad_body", "JSON object"),
        ("POST", "/v1/sessions/nope/step", json.dumps({"rgb": png}), 404, "unknown_session", "'nope'"),
        ("POST", step, "{not json", 400, "not_json", "not JSON"),
        ("POST", step, "", 400, "empty_body", "empty"),
        ("POST", step, json.dumps({"rgb": "A" * 300_000}), 413, "body_too_large", "limit"),
        ("GET", "/v1/nothing", "", 404, "not_found", "/v1/nothing"),
    ]
    for method, path, body, status, code, text in cases:
        got, payload = raw(srv.port, method, path, body.encode(), auth)
        assert (got, payload["error"]["code"]) == (status, code), (path, body[:40], payload)
        assert text in payload["error"]["message"], payload
    got, payload = raw(srv.port, "POST", step, json.dumps({"rgb": png}).encode(), {"Authorization": "Bearer x"})
    assert got == 401 and "wrong bearer token" in payload["error"]["message"]
    # oversized body sent chunked (no Content-Length): still refused while reading
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
    conn.request("POST", step, body=iter([b"{\"rgb\": \"" + b"A" * 100_000] * 3 + [b"\"}"]), headers=auth,
                 encode_chunked=True)
    resp = conn.getresponse()
    assert resp.status == 413 and json.loads(resp.read())["error"]["code"] == "body_too_large"
    conn.close()
    c.create_session("second")
    with pytest.raises(ServerError) as e:
        c.create_session("third")
    assert e.value.status == 429 and "cap of 2 sessions" in e.value.message
    # the good session is unaffected: its step counter continues, the server is healthy
    assert c.step(good, frames(0, 1)[0])["step"] == 2
    assert c.health()["status"] == "ok" and srv.thread.is_alive()


def test_a_detector_policy_needs_boxes_and_takes_the_robots(start_server, detector_export):
    """The compiled paper's l_t comes from a detector at every observation: a policy trained so
    refuses a bare image when the server has no image detector (the embedded simulator's
    boxes are ground truth), names the fix, and acts on the robot's own boxes."""
    c = PolicyClient(start_server(export=detector_export).url)
    assert c.info()["boxes_used"]
    sid = c.create_session("Walk to the red chair and stop.", landmarks=["red chair"])["session_id"]
    rgb = frames(0, 1)[0]
    with pytest.raises(ServerError) as e:
        c.step(sid, rgb)
    assert e.value.status == 422 and e.value.code == "boxes_required" and "boxes" in e.value.message
    reply = c.step(sid, rgb, boxes=[{"slot": 0, "box": [10, 12, 30, 40]}])
    assert reply["step"] == 1 and reply["action"]["name"]
    assert c.health()["status"] == "ok"



JSON = {"Content-Type": "application/json"}


@pytest.mark.filterwarnings("ignore::PIL.Image.DecompressionBombWarning")  # printed once by the server
def test_an_image_too_large_to_decode_is_a_413_read_from_its_header(start_server):
    """A small body can declare a huge image (a decompression bomb): its size is read from the
    header and refused before a pixel is decoded, whether PIL's own guard fires (20000 x 20000:
    its error; 10000 x 10000: its warning) or only the server's limit (5000 x 5000); the expected
    frame size is checked from the header too, so a truncated file of the wrong aspect is refused
    for its size. The server carries on."""
    srv = start_server()
    c = PolicyClient(srv.url)
    sid = c.create_session("Walk to the red chair and stop.")["session_id"]
    step = f"/v1/sessions/{sid}/step"
    bomb = blank_png(20000, 20000)
    assert len(bomb) < 100_000
    good = encode_png(frames(0, 1)[0])
    cases = [
        ({"rgb": bomb}, 413, "image_too_large", "field 'rgb'"),
        ({"rgb": blank_png(10000, 10000)}, 413, "image_too_large", "field 'rgb'"),
        ({"rgb": blank_png(5000, 5000)}, 413, "image_too_large", "5000x5000"),
        ({"rgb": good, "depth": bomb}, 413, "image_too_large", "field 'depth'"),
        ({"rgb": blank_png(64, 32, rows=0)}, 422, "wrong_image_size", "64x32"),
        ({"rgb": good, "depth": blank_png(32, 32, rows=0)}, 422, "wrong_image_size", "depth is 32x32"),
        ({"rgb": blank_png(64, 64, rows=0)}, 422, "bad_image", "field 'rgb' is not a readable PNG"),
    ]
    for body, status, code, text in cases:
        got, payload = raw(srv.port, "POST", step, json.dumps(body).encode(), JSON)
        assert (got, payload["error"]["code"]) == (status, code), (code, payload)
        assert text in payload["error"]["message"], payload
    with warnings.catch_warnings():  # PIL's warning raised as an error (python -W error) is the client's too
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        got, payload = raw(srv.port, "POST", step, json.dumps({"rgb": blank_png(10000, 10000)}).encode(), JSON)
    assert (got, payload["error"]["code"]) == (413, "image_too_large"), payload
    assert c.step(sid, frames(0, 1)[0])["step"] == 1  # nothing refused reached the session
    assert c.health()["status"] == "ok" and srv.thread.is_alive()


def test_a_body_not_sent_as_json_is_a_415_and_no_cors_headers_are_sent(start_server):
    """A browser sends a cross-origin text/plain (or form) POST without a CORS preflight: the
    server takes only application/json bodies, so on a server without a token a web page cannot
    open or step sessions; it sends no CORS headers, so the preflight a JSON POST needs fails."""
    srv = start_server()
    body = json.dumps({"instruction": "Walk to the red chair and stop."}).encode()
    origin = {"Origin": "https://evil.example"}
    for headers in ({"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"},
                    {"Content-Type": "multipart/form-data; boundary=x"}, {}):
        got, payload = raw(srv.port, "POST", "/v1/sessions", body, {**origin, **headers})
        assert (got, payload["error"]["code"]) == (415, "unsupported_media_type"), (headers, payload)
        assert "application/json" in payload["error"]["message"]
    assert PolicyClient(srv.url).health()["sessions"] == 0
    got, headers, created = raw_response(srv.port, "POST", "/v1/sessions", body,
                                         {**origin, "Content-Type": "application/json; charset=utf-8"})
    assert got == 201 and not any(h.startswith("access-control-") for h in headers)
    sid = created["session_id"]
    step = {"rgb": encode_png(frames(0, 1)[0])}
    text_plain = {"Content-Type": "text/plain"}
    assert raw(srv.port, "POST", f"/v1/sessions/{sid}/step", json.dumps(step).encode(), text_plain)[0] == 415
    assert raw(srv.port, "POST", f"/v1/sessions/{sid}/reset")[0] == 200  # a reset without a body needs no type
    got, headers, _ = raw_response(srv.port, "OPTIONS", "/v1/sessions", headers={
        **origin, "Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "content-type"})
    assert got >= 400 and not any(h.startswith("access-control-") for h in headers)


def test_a_box_outside_the_image_is_a_422_naming_it(start_server, detector_export):
    """A box is in pixels of the frame sent: one partly outside is clipped to the frame; one
    entirely outside, empty after clipping, or not finite is refused naming its place in the list,
    before the session's state moves."""
    srv = start_server(export=detector_export)
    c = PolicyClient(srv.url)
    sid = c.create_session("Walk to the red chair, then the table.", landmarks=["red chair", "table"])["session_id"]
    rgb = frames(0, 1)[0]
    inside = {"slot": 0, "box": [10, 12, 30, 40]}
    step = f"/v1/sessions/{sid}/step"
    rgb_b64 = encode_png(rgb)
    cases = [
        ([inside, {"slot": 1, "box": [100, 10, 120, 30]}], "boxes[1]", "entirely outside the 64x64 image"),
        ([{"phrase": "table", "box": [-40, -40, -5, -5]}], "boxes[0]", "entirely outside the 64x64 image"),
        ([{"slot": 0, "box": [64, 0, 80, 20]}], "boxes[0]", "entirely outside the 64x64 image"),
        ([{"slot": 0, "box": [10, 10, 10, 20]}], "boxes[0]", "x0 < x1"),
        ([{"slot": 0, "box": [30, 10, 20, 20]}], "boxes[0]", "x0 < x1"),
        ([{"slot": 0, "box": [float("nan"), 10, 20, 20]}], "boxes[0]", "finite"),
        ([{"slot": 0, "box": [0, 0, 1e400, 20]}], "boxes[0]", "finite"),
    ]
    for boxes, where, text in cases:
        got, payload = raw(srv.port, "POST", step, json.dumps({"rgb": rgb_b64, "boxes": boxes}).encode(), JSON)
        assert got == 422 and payload["error"]["message"].startswith(where), (boxes, payload)
        assert text in payload["error"]["message"], payload
    reply = c.step(sid, rgb, boxes=[inside, {"slot": 1, "box": [-10, 50, 30, 90]}])  # partly outside: clipped
    assert reply["step"] == 1 and reply["boxes"] == "client"
    session = srv.service.sessions.get(sid)
    (boxes, valid), _source = srv.service._boxes({"boxes": [{"slot": 1, "box": [-10, 48, 32, 96]}]}, session, rgb)
    assert boxes[0, 1].tolist() == [0.0, 0.75, 0.5, 1.0] and valid[0].tolist() == [False, True]


def test_a_goal_code_run_is_served_on_goal_codes(start_server, tmp_path):
    """A run trained on goal codes (data.instruction=goal_code, the control of docs/diagnosis.md)
    reads "Go to the <landmark>." from its robot: such an instruction opens and resets a session
    and the agent reads exactly that text; any other instruction is a 422 naming the form, and
    the server carries on. ``info`` says what the run reads, which ``finevln drive`` follows."""
    from finevln.datasets.instructions import goal_code, parse_goal_code
    from finevln.serve.export import export_policy
    from serve_helpers import make_tiny_run

    _root, run = make_tiny_run(tmp_path, fine=False, extra=("data.instruction=goal_code",))
    c = PolicyClient(start_server(export=export_policy(run, tmp_path / "export")).url)
    assert c.info()["instruction"] == "goal_code"
    with pytest.raises(ServerError) as e:
        c.create_session("Walk past the sofa and stop at the red chair.")
    assert e.value.status == 422 and "Go to the <landmark>." in e.value.message
    sid = c.create_session("Go to the red chair.")["session_id"]
    reply = c.step(sid, frames(0, 1)[0])
    assert reply["step"] == 1 and reply["action"]["name"]
    with pytest.raises(ServerError) as e:
        c.reset(sid, "Turn left.")
    assert e.value.status == 422
    c.reset(sid, "Go to the blue lamp.")
    assert c.health()["status"] == "ok"
    ep = SimpleNamespace(landmark_names=("sofa", "tall green plant"), episode_id="e")
    assert parse_goal_code(goal_code(ep)) == "tall green plant" and parse_goal_code("Go to the .") is None
