"""The HTTP face of ``PolicyService`` (FastAPI on uvicorn).

Endpoints (JSON bodies; images as base64 PNG/JPEG strings inside the JSON):

- ``GET  /v1/health``                    liveness, session count (no token needed)
- ``GET  /v1/info``                      model, action space, expected image size, version
- ``POST /v1/sessions``                  {instruction, intrinsics?, options?} -> {session_id, landmarks, ...}
- ``POST /v1/sessions/{id}/step``        {rgb, depth?, boxes?} -> {action | waypoint, stop, latency_ms}
- ``POST /v1/sessions/{id}/reset``       {instruction?, options?} -> a fresh episode in the same session
- ``DELETE /v1/sessions/{id}``

Every error is ``{"error": {"code", "message", "status"}}`` with a 4xx status (5xx only for a bug,
and the server keeps running). Bodies are read with a size cap before parsing; nothing on the
wire is unpickled or executed. ``token``: every endpoint but health needs
``Authorization: Bearer <token>``. TLS: pass ``ssl_certfile``/``ssl_keyfile`` to ``serve``
(uvicorn's own options).

Untrusted input: a body must be sent as ``Content-Type: application/json`` (415
``unsupported_media_type`` otherwise; a reset may have no body). An image's size is read from its
header before a pixel is decoded: more than ``MAX_IMAGE_PIXELS`` (4096 x 4096, PIL's decompression
bomb guard included) is 413 ``image_too_large``, a frame of the wrong aspect (or a depth image not
the rgb's size) 422 ``wrong_image_size``, an undecodable one 422 ``bad_image``; each names its
field. ``boxes`` are pixels of the frame sent: a box partly outside it is clipped to it, one
entirely outside it is 422 ``box_outside_image`` naming its place (``boxes[2]: ... entirely
outside the 64x64 image``); an empty or non-finite box is 422 ``bad_field``.

CORS: the server sends no CORS headers, so a web page of another origin can neither read its
answers nor pass the preflight a JSON POST needs, and the JSON-only rule keeps it from opening
sessions with the "simple" (text/plain or form) POSTs a browser sends without one. A browser
client served from its own origin needs ``create_app(...)`` wrapped in FastAPI's
``CORSMiddleware`` with an explicit ``allow_origins`` list (never ``"*"`` on a tokenless server).
"""

# no `from __future__ import annotations`: FastAPI reads the handlers' annotations as objects

import hmac
import json
import logging
from typing import Any

from finevln.serve.service import PolicyService
from finevln.serve.sessions import ServeError

DEFAULT_MAX_BODY = 8 * 1024 * 1024  # a 640x480 PNG in base64 is ~1.2 MB; room for depth and boxes
log = logging.getLogger("finevln.serve")


def create_app(service: PolicyService, *, token: str | None = None, max_body_bytes: int = DEFAULT_MAX_BODY) -> Any:
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse
    from starlette.concurrency import run_in_threadpool
    from starlette.exceptions import HTTPException as StarletteHTTPException

    app = FastAPI(title="finevln policy server", version=service.info()["finevln_version"],
                  docs_url=None, redoc_url=None, openapi_url=None)

    def error(e: ServeError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if e.status == 401 else None
        return JSONResponse(e.as_json(), status_code=e.status, headers=headers)

    @app.exception_handler(ServeError)
    async def _serve_error(request: Request, e: ServeError) -> JSONResponse:
        return error(e)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, e: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(e.status_code, "http_error")
        return error(ServeError(e.status_code, code, f"{request.method} {request.url.path}: {e.detail}"))

    @app.exception_handler(Exception)
    async def _bug(request: Request, e: Exception) -> JSONResponse:  # logged; the server keeps serving
        log.exception("unhandled error in %s %s", request.method, request.url.path)
        return error(ServeError(500, "internal_error", f"{type(e).__name__}: {e}"))

    def check_token(request: Request) -> None:
        if token is None:
            return
        header = request.headers.get("authorization", "")
        if not header.lower().startswith("bearer "):
            raise ServeError(401, "unauthorized", "missing 'Authorization: Bearer <token>' header")
        if not hmac.compare_digest(header[7:].strip().encode(), token.encode()):
            raise ServeError(401, "unauthorized", "wrong bearer token")

    async def read_json(request: Request, required: bool = True) -> Any:
        # only application/json: a browser sends text/plain or form bodies across origins without
        # a CORS preflight, and this server answers no preflight (no CORS headers)
        media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if media_type and media_type != "application/json":
            raise ServeError(415, "unsupported_media_type", f"Content-Type is {media_type!r}; send the body as "
                             "JSON with 'Content-Type: application/json'")
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > max_body_bytes:
            raise ServeError(413, "body_too_large", f"body is {declared} bytes; the limit is {max_body_bytes}")
        chunks, size = [], 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > max_body_bytes:
                raise ServeError(413, "body_too_large", f"body exceeds the limit of {max_body_bytes} bytes")
            chunks.append(chunk)
        raw = b"".join(chunks)
        if not raw.strip():
            if required:
                raise ServeError(400, "empty_body", "the body is empty; send a JSON object")
            return {}
        if not media_type:
            raise ServeError(415, "unsupported_media_type", "the body has no Content-Type; send it as JSON with "
                             "'Content-Type: application/json'")
        try:
            body = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as e:
            raise ServeError(400, "not_json", f"the body is not JSON ({e})") from None
        if not isinstance(body, dict):
            raise ServeError(422, "bad_body", f"the body must be a JSON object, got {type(body).__name__}")
        return body

    @app.get("/v1/health")
    async def health() -> Any:
        return service.health()

    @app.get("/v1/info")
    async def info(request: Request) -> Any:
        check_token(request)
        return service.info()

    @app.post("/v1/sessions", status_code=201)
    async def create(request: Request) -> Any:
        check_token(request)
        body = await read_json(request)
        return await run_in_threadpool(service.create, body)

    @app.post("/v1/sessions/{sid}/step")
    async def step(sid: str, request: Request) -> Any:
        check_token(request)
        body = await read_json(request)
        return await run_in_threadpool(service.step, sid, body)

    @app.post("/v1/sessions/{sid}/reset")
    async def reset(sid: str, request: Request) -> Any:
        check_token(request)
        body = await read_json(request, required=False)
        return await run_in_threadpool(service.reset, sid, body)

    @app.delete("/v1/sessions/{sid}")
    async def delete(sid: str, request: Request) -> Any:
        check_token(request)
        return service.delete(sid)

    return app


def make_server(service: PolicyService, *, host: str = "127.0.0.1", port: int = 8000, token: str | None = None,
                max_body_bytes: int = DEFAULT_MAX_BODY, ssl_certfile: str | None = None,
                ssl_keyfile: str | None = None, log_level: str = "warning") -> Any:
    """A ``uvicorn.Server`` (call ``.run()``, or run it in a thread and set ``should_exit``)."""
    import uvicorn

    app = create_app(service, token=token, max_body_bytes=max_body_bytes)
    config = uvicorn.Config(app, host=host, port=port, log_level=log_level, access_log=False,
                            ssl_certfile=ssl_certfile, ssl_keyfile=ssl_keyfile, timeout_keep_alive=30)
    return uvicorn.Server(config)
