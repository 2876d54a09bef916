"""A small client for ``finevln serve``: the standard library only (``http.client`` with one
kept-alive connection), so a robot's computer needs nothing beyond Python, numpy and Pillow.

    client = PolicyClient("http://127.0.0.1:8000", token=None)
    sid = client.create_session("Walk past the sofa and stop at the red chair.")["session_id"]
    reply = client.step(sid, rgb)          # rgb: (H, W, 3) uint8
    reply["action"], reply["stop"], reply["latency_ms"]

One ``PolicyClient`` per thread (a connection carries one request at a time).
"""

from __future__ import annotations

import base64
import http.client
import io
import json
import ssl
import time
from typing import Any
from urllib.parse import urlsplit

import numpy as np


class ServerError(RuntimeError):
    """A 4xx/5xx answer: ``status``, ``code`` and the server's message."""

    def __init__(self, status: int, code: str, message: str) -> None:
        super().__init__(f"HTTP {status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


def encode_png(rgb: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", compress_level=1)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="JPEG", quality=quality)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def encode_depth_mm(depth_m: np.ndarray) -> str:
    """Metric depth -> a 16-bit PNG in millimetres (0 = unknown), base64."""
    from PIL import Image

    mm = np.clip(np.nan_to_num(np.asarray(depth_m) * 1000.0), 0, 65535).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


class PolicyClient:
    def __init__(self, url: str, *, token: str | None = None, timeout_s: float = 30.0,
                 ssl_context: ssl.SSLContext | None = None) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"server URL {url!r}: use http://HOST:PORT or https://HOST:PORT")
        self.scheme, self.host = parts.scheme, parts.hostname
        self.port = parts.port or (443 if parts.scheme == "https" else 80)
        self.prefix = parts.path.rstrip("/")
        self.token, self.timeout_s, self.ssl_context = token, timeout_s, ssl_context
        self._conn: http.client.HTTPConnection | None = None
        self.last_roundtrip_ms = 0.0

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            if self.scheme == "https":
                self._conn = http.client.HTTPSConnection(self.host, self.port, timeout=self.timeout_s,
                                                         context=self.ssl_context)
            else:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
        return self._conn

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def request(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode("utf-8")
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        started = time.perf_counter()
        for attempt in (0, 1):  # one retry when a kept-alive connection was closed by the server
            conn = self._connection()
            try:
                conn.request(method, self.prefix + path, body=data, headers=headers)
                resp = conn.getresponse()
                raw = resp.read()
                break
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError):
                self.close()
                if attempt:
                    raise
        self.last_roundtrip_ms = 1e3 * (time.perf_counter() - started)
        try:
            payload = json.loads(raw) if raw else {}
        except ValueError:
            payload = {"error": {"code": "not_json", "message": raw[:200].decode("utf-8", "replace")}}
        if resp.status >= 400:
            err = payload.get("error", {}) if isinstance(payload, dict) else {}
            raise ServerError(resp.status, str(err.get("code", "error")), str(err.get("message", payload)))
        return payload

    # --- the API ------------------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        return self.request("GET", "/v1/health")

    def info(self) -> dict[str, Any]:
        return self.request("GET", "/v1/info")

    def create_session(self, instruction: str, *, intrinsics: Any = None, landmarks: list[str] | None = None) -> dict[str, Any]:
        body: dict[str, Any] = {"instruction": instruction}
        if intrinsics is not None:
            body["intrinsics"] = dict(intrinsics) if isinstance(intrinsics, dict) else np.asarray(intrinsics, dtype=float).tolist()
        if landmarks is not None:
            body["options"] = {"landmarks": list(landmarks)}
        return self.request("POST", "/v1/sessions", body)

    def step(self, session_id: str, rgb: np.ndarray, *, depth_m: np.ndarray | None = None,
             boxes: list[dict[str, Any]] | None = None, image_format: str = "png") -> dict[str, Any]:
        """``rgb`` (H, W, 3) uint8; ``depth_m`` metres; ``boxes`` [{"slot": j, "box": [x0, y0, x1, y1]}] in pixels."""
        body: dict[str, Any] = {"rgb": encode_png(rgb) if image_format == "png" else encode_jpeg(rgb)}
        if depth_m is not None:
            body["depth"] = encode_depth_mm(depth_m)
        if boxes is not None:
            body["boxes"] = boxes
        return self.request("POST", f"/v1/sessions/{session_id}/step", body)

    def reset(self, session_id: str, instruction: str | None = None) -> dict[str, Any]:
        return self.request("POST", f"/v1/sessions/{session_id}/reset",
                            {"instruction": instruction} if instruction else {})

    def delete(self, session_id: str) -> dict[str, Any]:
        return self.request("DELETE", f"/v1/sessions/{session_id}")


def command_of(reply: dict[str, Any]) -> int | tuple[float, float, bool]:
    """A step reply -> what ``NavEnv`` executes (the evaluator's agent contract)."""
    if reply.get("waypoint") is not None:
        w = reply["waypoint"]
        return float(w["forward_m"]), float(w["turn_rad"]), bool(reply["stop"])
    return int(reply["action"]["id"])


class RemoteAgent:
    """The evaluator's ``Agent`` over HTTP: ``reset(episode)`` opens a session, ``act(obs)``
    sends the frame (and, where the policy reads boxes, the simulator's boxes of the episode's
    landmarks, as ``PolicyAgent`` computes them in process) and returns the command."""

    def __init__(self, client: PolicyClient) -> None:
        self.client = client
        self.info = client.info()
        self.session_id: str | None = None
        self.landmark_ids: list[int] = []
        self.latencies: list[dict[str, float]] = []

    def reset(self, episode: Any) -> None:
        if self.session_id is not None:
            try:
                self.client.delete(self.session_id)
            except ServerError:
                pass  # already expired
        from finevln.datasets.instructions import instruction_text

        # what the served run was trained to read (info's "instruction": original or goal_code)
        mode = str(self.info.get("instruction") or "original")
        self.session_id = self.client.create_session(instruction_text(mode, episode))["session_id"]
        self.landmark_ids = [int(i) for i in getattr(episode, "landmark_ids", ())][: int(self.info["num_slots"] or 0)]

    def _boxes(self, obs: Any) -> list[dict[str, Any]] | None:
        if not self.info.get("boxes_used"):
            return None
        cols = {int(e): i for i, e in enumerate(obs.entity_ids)}
        return [{"slot": j, "box": [float(x) for x in obs.boxes[cols[e]]]} for j, e in enumerate(self.landmark_ids)
                if e in cols and bool(obs.visible[cols[e]])]

    def act(self, obs: Any) -> int | tuple[float, float, bool]:
        reply = self.client.step(self.session_id, np.asarray(obs.rgb), boxes=self._boxes(obs))
        self.latencies.append({**reply["latency_ms"], "roundtrip": self.client.last_roundtrip_ms})
        return command_of(reply)

    def close(self) -> None:
        if self.session_id is not None:
            try:
                self.client.delete(self.session_id)
            except ServerError:
                pass
            self.session_id = None
