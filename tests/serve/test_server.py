"""A real ``finevln serve`` on 127.0.0.1 (a free port): session lifecycle, concurrent sessions
that must not mix, auth on and off, idle expiry, and bad input answered with a 4xx JSON error
that names the problem while the server and the other sessions carry on."""

import base64
import http.client
import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from finevln.serve.client import PolicyClient, ServerError

FRAME = (64, 64, 3)


def frames(seed, n):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, FRAME, dtype=np.uint8) for _ in range(n)]


def raw(url_port, method, path, body=b"", headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", url_port, timeout=10)
    conn.request(method, path, body=body, headers=headers or {})
    resp = conn.getresponse()
    data = resp.read()
    conn.close()
    return resp.status, json.loads(data)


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

        assert all(torch.equal(a, b) for a, b in zip(session.agent.history, ref.history))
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
    small = c.step.__globals__["encode_png"](np.zeros((32, 48, 3), np.uint8))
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

