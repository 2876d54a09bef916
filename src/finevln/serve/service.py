"""``PolicyService``: an exported policy behind a session API, without HTTP (the server wraps it;
the benchmark calls it in-process to measure the HTTP overhead).

Requests and responses are plain JSON-able dicts; images arrive as base64 PNG or JPEG (never a
pickle or any format that runs code). Every refusal is a ``ServeError`` naming what is wrong.
Model compute (the processor's f_enc + policy) runs under one lock: torch uses its own threads inside
one call, and sessions never share state because each has its own ``PolicyAgent.fork()``. Steps of
different sessions that arrive within the batching window run as one forward (``serve.batching``).
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from finevln.serve.batching import PendingStep, StepBatcher
from finevln.serve.sessions import ServeError, Session, SessionStore

DEFAULT_BATCH_WINDOW_MS = 3.0

# below PIL's own DecompressionBombWarning threshold (~89 M pixels), so every image PIL warns
# about (or refuses, past twice that) is refused here as too large, before decoding
MAX_IMAGE_PIXELS = 4096 * 4096


def _field(body: Any, name: str, kinds: tuple[type, ...], required: bool = True) -> Any:
    if not isinstance(body, dict):
        raise ServeError(422, "bad_body", f"the body must be a JSON object, got {type(body).__name__}")
    if name not in body or body[name] is None:
        if required:
            raise ServeError(422, "missing_field", f"missing field {name!r}")
        return None
    value = body[name]
    if not isinstance(value, kinds) or isinstance(value, bool) and bool not in kinds:
        names = " or ".join(k.__name__ for k in kinds)
        raise ServeError(422, "bad_field", f"field {name!r} must be {names}, got {type(value).__name__}")
    return value


def decode_image(data: str, name: str, *, mode: str,
                 expect_size: Callable[[int, int], None] | None = None) -> np.ndarray:
    """base64 PNG/JPEG -> ``(H, W, 3) uint8`` (mode "rgb") or ``(H, W) uint16`` (mode "depth").

    ``Image.open`` reads only the header, so the declared size is checked (at most
    ``MAX_IMAGE_PIXELS``: 413; ``expect_size(width, height)``, the caller's expected size) before a
    pixel is decoded: a few KB of PNG can declare gigabytes of pixels."""
    from PIL import Image, UnidentifiedImageError

    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise ServeError(422, "bad_image", f"field {name!r} is not valid base64") from None
    try:
        with Image.open(io.BytesIO(raw), formats=["PNG", "JPEG"]) as img:
            if img.width * img.height > MAX_IMAGE_PIXELS:
                raise ServeError(413, "image_too_large", f"field {name!r}: {img.width}x{img.height} is too large; "
                                 f"at most {MAX_IMAGE_PIXELS} pixels")
            if expect_size is not None:
                expect_size(img.width, img.height)
            if mode == "depth" and img.mode not in ("I;16", "I;16B", "I", "L"):
                raise ServeError(422, "bad_image", f"field {name!r}: depth must be a 16-bit grey PNG in millimetres, "
                                 f"got mode {img.mode}")
            img.load()
            if mode == "rgb":
                return np.array(img.convert("RGB"), dtype=np.uint8)  # writable copy
            return np.array(img, dtype=np.uint16)
    except ServeError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        # PIL's own guard in Image.open, from the header (its warning is an exception under -W error)
        raise ServeError(413, "image_too_large", f"field {name!r}: {e}; at most {MAX_IMAGE_PIXELS} pixels") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise ServeError(422, "bad_image", f"field {name!r} is not a readable PNG or JPEG ({type(e).__name__}: {e})") from None


def _intrinsics(value: Any) -> list[list[float]] | None:
    if value is None:
        return None
    if isinstance(value, dict):
        try:
            fx, fy, cx, cy = (float(value[k]) for k in ("fx", "fy", "cx", "cy"))
        except (KeyError, TypeError, ValueError):
            raise ServeError(422, "bad_field", "intrinsics as an object needs numbers fx, fy, cx, cy") from None
        k = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    else:
        try:
            k = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ServeError(422, "bad_field", "intrinsics must be a 3x3 matrix or {fx, fy, cx, cy}") from None
        if k.shape != (3, 3):
            raise ServeError(422, "bad_field", f"intrinsics must be 3x3, got shape {list(k.shape)}")
        k = k.tolist()
    if not (k[0][0] > 0 and k[1][1] > 0) or not np.isfinite(np.asarray(k)).all():
        raise ServeError(422, "bad_field", "intrinsics: focal lengths fx, fy must be positive and finite")
    return k


def check_size(width: int, height: int, trained_hw: tuple[int, int] | None) -> None:
    """The policy's processor (the vision tower; Qwen2.5-VL's own resize) resizes every frame to its
    input size, so any size works whose aspect ratio is the training frames' (a different one would
    stretch the view); tiny frames are refused."""
    w, h = width, height
    if min(h, w) < 16:
        raise ServeError(422, "wrong_image_size", f"rgb is {w}x{h}; at least 16 px a side")
    if trained_hw is not None:
        th, tw = trained_hw
        if abs(w / h - tw / th) > 0.01 * tw / th:
            raise ServeError(422, "wrong_image_size", f"rgb is {w}x{h} (aspect {w / h:.3f}); this policy was trained "
                             f"on {tw}x{th} frames (aspect {tw / th:.3f}): send that size or one of the same aspect")


def _client_box(value: Any, where: str, width: int, height: int) -> np.ndarray:
    """A client's box ``[x0, y0, x1, y1]`` in pixels of the frame sent -> normalised xyxy. A box
    partly outside the frame is clipped to it; one entirely outside (nothing left after clipping),
    empty, or not finite is refused: a degenerate box would reach l_t as a landmark seen nowhere."""
    try:
        b = np.asarray(value, dtype=np.float64).reshape(4)
    except (TypeError, ValueError):
        raise ServeError(422, "bad_field", f"{where}.box must be 4 numbers x0, y0, x1, y1 in pixels") from None
    if not np.isfinite(b).all():
        raise ServeError(422, "bad_field", f"{where}.box={b.tolist()} must be finite numbers")
    if b[2] <= b[0] or b[3] <= b[1]:
        raise ServeError(422, "bad_field", f"{where}.box={b.tolist()} must satisfy x0 < x1, y0 < y1")
    clipped = b.clip(0, [width, height, width, height])
    if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
        raise ServeError(422, "box_outside_image", f"{where}: box {b.tolist()} is entirely outside the "
                         f"{width}x{height} image")
    return (clipped / np.array([width, height, width, height])).astype(np.float32)


class PolicyService:
    def __init__(self, export_dir: str | Path, *, max_sessions: int = 16, idle_timeout_s: float = 300.0,
                 detector_at_inference: bool = False, device: str = "cpu", clock: Any = time.monotonic,
                 model_dir: str | Path | None = None, batch_window_ms: float = DEFAULT_BATCH_WINDOW_MS) -> None:
        """``model_dir``: a Qwen2.5-VL policy's model directory on this machine (the export records
        the one it was trained with and does not copy it; loading refuses a missing one).
        ``batch_window_ms``: concurrent sessions' steps that arrive within this window run as one
        forward (``finevln.serve.batching``; 0 = one step at a time); a backbone whose rows are not
        independent (Qwen2.5-VL's generation) is always served one step at a time."""
        from finevln.core.version import __version__ as version  # noqa: F401
        from finevln.eval.agent import PolicyAgent
        from finevln.eval.exported import PARSES, is_export, verify_export

        export_dir = Path(export_dir)
        if not is_export(export_dir):
            raise ValueError(f"{export_dir}: not an exported policy (no finevln manifest.json); make one with "
                             "`finevln export RUN --out DIR`")
        self.manifest = verify_export(export_dir)
        self.dir = export_dir
        self.agent = PolicyAgent.from_checkpoint(export_dir, device=device, detector_at_inference=detector_at_inference,
                                                 model_dir=model_dir)
        self.served = json.loads((export_dir / "policy.json").read_text())
        from finevln.prepare.parsing import ParseCache

        self.parses = ParseCache(export_dir / PARSES)
        self.parser = self.served["parser"]
        self.sessions = SessionStore(max_sessions, idle_timeout_s, clock=clock)
        self.model_lock = threading.Lock()
        if batch_window_ms < 0:
            raise ValueError(f"batch_window_ms={batch_window_ms}: must be >= 0 (0 = no batching)")
        self.batcher = None
        if batch_window_ms > 0 and getattr(self.agent.policy.backbone, "batchable_act", False):
            self.batcher = StepBatcher(batch_window_ms / 1e3, self.model_lock, lambda: len(self.sessions))
        self.started = time.time()
        self.steps_served = 0
        size = self.served.get("image_size")
        self.image_hw = (int(size["height"]), int(size["width"])) if size else None
        self._detector = None

    # --- read-only endpoints ------------------------------------------------------------------
    def health(self) -> dict[str, Any]:
        return {"status": "ok", "sessions": len(self.sessions), "max_sessions": self.sessions.max_sessions,
                "uptime_s": round(time.time() - self.started, 1), "steps_served": self.steps_served}

    def info(self) -> dict[str, Any]:
        from finevln.core.version import __version__

        s = self.served
        return {"finevln_version": __version__, "model": s["model"], "action_space": s["action_space"],
                "image_size": s.get("image_size"), "image_size_note": "the trained frame size; other sizes of the same aspect ratio are resized by the policy's processor", "intrinsics": s.get("intrinsics"),
                "history_frames": s.get("history_frames"), "num_slots": s.get("num_slots"),
                "parser": s["parser"], "location_token": s.get("location_token"),
                "boxes_used": bool(self.agent.detect_boxes), "detector": (s.get("detector") or {}).get("name"),
                "instruction": self.agent.cfg.data.instruction,
                "idle_timeout_s": self.sessions.idle_timeout_s, "max_sessions": self.sessions.max_sessions,
                "manifest_files": len(self.manifest["files"])}

    # --- sessions -----------------------------------------------------------------------------
    def _landmarks(self, instruction: str, given: Any) -> tuple[list[str], str]:
        if given is not None:
            if not isinstance(given, list) or not all(isinstance(x, str) and x.strip() for x in given):
                raise ServeError(422, "bad_field", "options.landmarks must be a list of non-empty strings")
            return [str(x) for x in given], "client"
        hit = self.parses.get(instruction, self.parser["name"], self.parser.get("version") or "")
        if hit is not None:
            return hit, f"cache ({self.parser['name']})"
        from finevln.prepare.parsing import ParserConfig, build_parser

        # the gt parser reads the simulator's episode and an llm parser needs its endpoint: an
        # instruction outside the cache is parsed by the rule-based parser, and the answer says so
        name = self.parser["name"] if self.parser["name"] == "rules" else "rules"
        return [str(p) for p in build_parser(ParserConfig(name=name)).parse(instruction)], (
            "rules" if name == self.parser["name"] else f"rules (fallback: {self.parser['name']} parse not cached)")

    def _episode(self, instruction: str) -> SimpleNamespace:
        """The episode a session's agent is reset with. A run trained on goal codes
        (``data.instruction=goal_code``, the diagnostic control of docs/diagnosis.md) reads its
        goal landmark from a robot's instruction of the same form, "Go to the <landmark>.", and
        refuses any other text with a 422 naming the form (its training never read one)."""
        episode = SimpleNamespace(instruction=instruction, landmark_ids=(), episode_id="served")
        if self.agent.cfg.data.instruction == "goal_code":
            from finevln.datasets.instructions import parse_goal_code

            goal = parse_goal_code(instruction)
            if goal is None:
                raise ServeError(422, "bad_field", "field 'instruction': this policy was trained on goal codes "
                                 "(data.instruction=goal_code); send 'Go to the <landmark>.'")
            episode.landmark_names = (goal,)
        return episode

    def create(self, body: Any) -> dict[str, Any]:
        instruction = _field(body, "instruction", (str,))
        if not instruction.strip():
            raise ServeError(422, "bad_field", "field 'instruction' is empty")
        if len(instruction) > 4000:
            raise ServeError(422, "bad_field", f"field 'instruction' is {len(instruction)} characters; at most 4000")
        intrinsics = _intrinsics(body.get("intrinsics"))
        options = _field(body, "options", (dict,), required=False) or {}
        unknown = sorted(set(options) - {"landmarks"})
        if unknown:
            raise ServeError(422, "bad_field", f"unknown option(s) {unknown}; known: landmarks")
        landmarks, source = self._landmarks(instruction, options.get("landmarks"))
        warnings = []
        trained_k = self.served.get("intrinsics")
        if intrinsics is not None and trained_k is not None:
            import math

            # the vertical field of view, 2 atan(cy / fy): independent of the resolution sent
            fov, trained = (math.degrees(2 * math.atan(k[1][2] / k[1][1])) for k in (intrinsics, trained_k))
            if abs(fov - trained) > 0.1 * trained:
                warnings.append(f"vertical field of view {fov:.1f} deg (from the intrinsics) differs from the training "
                                f"camera's {trained:.1f} deg: expect a field-of-view gap")
        episode = self._episode(instruction)

        def make(sid: str) -> Session:
            agent = self.agent.fork()
            with self.model_lock:  # the text encoder and tokenizer are shared
                agent.reset(episode, landmark_phrases=landmarks)
            now = self.sessions.clock()
            return Session(sid, agent, instruction, landmarks, intrinsics, now, now)

        session = self.sessions.add(make)
        return {"session_id": session.session_id, "landmarks": session.agent.phrases or landmarks[: self.agent.dims.num_slots],
                "parse_source": source, "warnings": warnings, "idle_timeout_s": self.sessions.idle_timeout_s}

    def reset(self, sid: str, body: Any = None) -> dict[str, Any]:
        session = self.sessions.get(sid)
        body = body or {}
        with session.lock:
            instruction = _field(body, "instruction", (str,), required=False) or session.instruction
            options = _field(body, "options", (dict,), required=False) or {}
            landmarks, source = (self._landmarks(instruction, options.get("landmarks"))
                                 if instruction != session.instruction or "landmarks" in options
                                 else (session.landmarks, "unchanged"))
            with self.model_lock:
                session.agent.reset(self._episode(instruction), landmark_phrases=landmarks)
            session.instruction, session.landmarks, session.steps, session.stopped = instruction, landmarks, 0, False
        return {"session_id": sid, "landmarks": session.agent.phrases, "parse_source": source}

    def delete(self, sid: str) -> dict[str, Any]:
        self.sessions.remove(sid)
        return {"session_id": sid, "deleted": True}

    # --- the step -----------------------------------------------------------------------------
    def _boxes(self, body: dict[str, Any], session: Session, rgb: np.ndarray) -> tuple[Any, str]:
        import torch

        s = self.agent.dims.num_slots
        given = body.get("boxes")
        if not self.agent.detect_boxes:
            return None, "ignored (l_t: learned no-box token)" if given else "none (l_t: learned no-box token)"
        h, w = rgb.shape[:2]
        boxes, valid = torch.zeros(1, s, 4), torch.zeros(1, s, dtype=torch.bool)
        if given is not None:
            if not isinstance(given, list):
                raise ServeError(422, "bad_field", "field 'boxes' must be a list of {slot or phrase, box: [x0,y0,x1,y1]}")
            phrases = session.agent.phrases
            for i, item in enumerate(given):
                if not isinstance(item, dict) or "box" not in item:
                    raise ServeError(422, "bad_field", f"boxes[{i}] must be an object with 'box' and 'slot' or 'phrase'")
                if "slot" in item:
                    j = item["slot"]
                    if not isinstance(j, int) or not 0 <= j < len(phrases):
                        raise ServeError(422, "bad_field", f"boxes[{i}].slot={j!r}: this session has {len(phrases)} landmark slot(s)")
                elif item.get("phrase") in phrases:
                    j = phrases.index(item["phrase"])
                else:
                    raise ServeError(422, "bad_field", f"boxes[{i}].phrase={item.get('phrase')!r} is not one of {phrases}")
                boxes[0, j] = torch.from_numpy(_client_box(item["box"], f"boxes[{i}]", w, h))
                valid[0, j] = True
            return (boxes, valid), "client"
        det = self.served.get("detector") or {}
        if det.get("name") == "simulator":
            raise ServeError(422, "boxes_required", "this policy reads detector boxes for l_t, and its configured "
                             "detector is the embedded simulator's ground truth, which cannot look at a camera image: "
                             "send 'boxes' from the robot's own detector")
        from finevln.core.config import from_dict
        from finevln.prepare.detection import DetectionFrame, DetectorConfig, build_detector

        if self._detector is None:
            self._detector = build_detector(from_dict(DetectorConfig, det, "detector"))
        found = self._detector.detect(DetectionFrame.from_image(rgb), session.agent.phrases)
        for j, box in enumerate(found):
            if box is not None:
                b = np.array([box.x0, box.y0, box.x1, box.y1], np.float32) / np.array([w, h, w, h], np.float32)
                boxes[0, j] = torch.from_numpy(b.clip(0, 1))
                valid[0, j] = True
        return (boxes, valid), f"server ({det.get('name')})"

    def step(self, sid: str, body: Any) -> dict[str, Any]:
        t0 = time.perf_counter()
        session = self.sessions.get(sid)
        rgb_b64 = _field(body, "rgb", (str,))
        depth_b64 = _field(body, "depth", (str,), required=False)
        rgb = decode_image(rgb_b64, "rgb", mode="rgb", expect_size=lambda w, h: check_size(w, h, self.image_hw))
        depth_used = "none"
        if depth_b64 is not None:
            def same_as_rgb(w: int, h: int) -> None:
                if (h, w) != rgb.shape[:2]:
                    raise ServeError(422, "wrong_image_size", f"depth is {w}x{h}, rgb is "
                                     f"{rgb.shape[1]}x{rgb.shape[0]}; they must match")

            decode_image(depth_b64, "depth", mode="depth", expect_size=same_as_rgb)
            depth_used = "accepted, not read by this policy (RGB only)"
        t_decode = time.perf_counter()
        with session.lock:
            if session.stopped:
                raise ServeError(409, "episode_stopped", f"session {sid!r} already returned stop; POST "
                                 f"/v1/sessions/{sid}/reset to start a new episode")
            boxes, box_source = self._boxes(body, session, rgb)
            command, timing = self._compute(session, rgb, boxes)
            session.steps += 1
            self.steps_served += 1
            out: dict[str, Any] = {"session_id": sid, "step": session.steps}
            if isinstance(command, (tuple, list)):
                forward_m, turn_rad, stop = command
                out.update(action=None, waypoint={"forward_m": float(forward_m), "turn_rad": float(turn_rad)},
                           stop=bool(stop))
            else:
                from finevln.core.actions import Action

                a = Action(int(command))
                out.update(action={"id": int(a), "name": a.name.lower()}, waypoint=None, stop=a == Action.STOP)
            session.stopped = bool(out["stop"])
        total = time.perf_counter() - t0
        queue = total - (t_decode - t0) - timing["vision"] - timing["policy"]  # the window and the lock
        out.update(boxes=box_source, depth=depth_used, batch_size=timing["batch_size"], latency_ms={
            "decode": round(1e3 * (t_decode - t0), 3), "queue": round(1e3 * max(0.0, queue), 3),
            "vision": round(1e3 * timing["vision"], 3), "policy": round(1e3 * timing["policy"], 3),
            "server_total": round(1e3 * total, 3)})
        return out

    def _compute(self, session: Session, rgb: np.ndarray, boxes: Any) -> tuple[Any, dict[str, float]]:
        """(the session's command, timing): batched with other sessions' steps (``batcher``) or
        alone under the model lock. ``vision`` and ``policy`` are the whole batch's times."""
        if self.batcher is not None:
            step = self.batcher.submit(PendingStep(session.agent, rgb, boxes))
            if step.error is not None:
                raise step.error
            return step.command, step.timing
        with self.model_lock:
            t_lock = time.perf_counter()
            batch = session.agent.observe_batch(SimpleNamespace(rgb=rgb), boxes=boxes)
            t_vision = time.perf_counter()
            command = session.agent.decide(batch)
            t_policy = time.perf_counter()
        return command, {"vision": t_vision - t_lock, "policy": t_policy - t_vision, "batch_size": 1}
