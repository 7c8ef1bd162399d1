"""The HTTP face of the server (DESIGN.md §5): content negotiation, the msgpack fast path, and every route.

``add_routes`` puts the routes on a :class:`PolicyApp` that ``server.app`` wires (settings, registry, metrics,
Zenoh); the predict route's OpenAPI document is ``server.openapi``'s.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
import urllib.parse
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import Receive, Scope, Send

from client import wire
from client.protocol import MSGPACK, TIMEOUT_HEADER
from server import service
from server.config import Settings
from server.errors import ApiError, bad_request
from server.metrics import Metrics
from server.openapi import JSON, PREDICT_OPENAPI, err_doc
from server.registry import Registry
from server.zenoh_transport import ZenohTransport

log = logging.getLogger("dpag.server")

CLIENT_CLOSED = 499  # nginx's status for a request whose client closed the connection before the answer
MSGPACK_TYPES = frozenset({MSGPACK, "application/x-msgpack", "application/vnd.msgpack"})


def _fmt(ctype: str | None, accept: str) -> str:
    if ctype in MSGPACK_TYPES:
        return "msgpack"
    if ctype == JSON:
        return "json"
    return "msgpack" if any(t in accept for t in MSGPACK_TYPES) else "json"


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _encode(obj: dict, fmt: str, status: int = 200, headers: dict | None = None) -> Response:
    if fmt == "msgpack":
        return Response(wire.packb(obj), status_code=status, media_type=MSGPACK, headers=headers)
    return Response(
        json.dumps(_jsonable(obj), allow_nan=False).encode(), status_code=status, media_type=JSON, headers=headers
    )


_HEADER_SAFE = "".join(chr(c) for c in range(0x20, 0x7F) if chr(c) != "%")


def header_safe(rid: str) -> str:
    """A request_id as an HTTP header value: printable ASCII as it is, anything else percent-encoded (UTF-8)."""
    return urllib.parse.quote(rid, safe=_HEADER_SAFE)


def _error(e: ApiError, fmt: str, rid: str | None = None) -> Response:
    headers = {}
    if e.retry_after_s is not None:
        headers["Retry-After"] = str(int(e.retry_after_s))
    if e.status == 401:
        headers["WWW-Authenticate"] = "Bearer"
    return _encode(e.body(rid), fmt, e.status, headers)


async def _read_body(headers: Headers, stream: AsyncIterator[bytes], limit: int) -> bytes:
    cl = headers.get("content-length")
    if cl is not None:
        try:
            n = int(cl)
        except ValueError:
            raise bad_request(f"Content-Length {cl[:40]!r} is not an integer") from None
        if n > limit:
            raise ApiError("payload_too_large", f"body is {n} bytes, over the limit of {limit} bytes", {"limit": limit})
    chunks, size = [], 0
    async for chunk in stream:
        size += len(chunk)
        if size > limit:
            raise ApiError("payload_too_large", f"body is over the limit of {limit} bytes", {"limit": limit})
        chunks.append(chunk)
    return b"".join(chunks)


def _content_type(headers: Headers) -> str | None:
    return (headers.get("content-type") or "").split(";")[0].strip().lower() or None


def predict_target(path: str) -> str | None | Literal[False]:
    """The model a predict path names: ``/v1/predict`` -> None (the default), ``/v1/models/NAME/predict`` ->
    NAME; False for any other path."""
    if path == "/v1/predict":
        return None
    if path.startswith("/v1/models/") and path.endswith("/predict"):
        name = path[len("/v1/models/") : -len("/predict")]
        if name and "/" not in name:
            return name
    return False


class PolicyApp(FastAPI):
    """FastAPI with the robots' hot path in front: a msgpack POST to a predict path goes straight to
    ``fast_predict``, past FastAPI's middleware stack, routing, request object and dependency solving (a third of
    the event loop's time per request, measured with py-spy). Every other request, a JSON predict included,
    takes the FastAPI routes, which call the same predict function."""

    fast_predict: Callable[[Headers, AsyncIterator[bytes], str | None], Awaitable[Response]]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            name = predict_target(scope["path"])
            if name is not False:
                request = Request(scope, receive)  # a plain Starlette request: no routing, no dependency solving
                if _content_type(request.headers) in MSGPACK_TYPES:
                    response = await self.fast_predict(request.headers, request.stream(), name)
                    await response(scope, receive, send)
                    return
        await super().__call__(scope, receive, send)


def add_routes(
    app: PolicyApp,
    s: Settings,
    registry: Registry,
    metrics: Metrics,
    zt: ZenohTransport | None,
    zenoh_warning: str | None,
) -> None:
    """Every HTTP route and the fast path on ``app``; ``zenoh_warning``: what ``/readyz`` says about an open
    Zenoh beside an API key (None: nothing to say)."""
    reload_lock = threading.Lock()

    @app.exception_handler(StarletteHTTPException)
    async def _http_exc(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        status = None if code != "http_error" else exc.status_code
        return _error(ApiError(code, str(exc.detail), status=status), "json")

    @app.exception_handler(RequestValidationError)
    async def _validation_exc(request: Request, exc: RequestValidationError):
        return _error(
            ApiError("invalid_request", "invalid request parameters", {"errors": str(exc.errors())[:500]}), "json"
        )

    def ready_problems() -> list[str]:
        problems = registry.ready_problems()
        if zt is not None and not zt.up:
            problems.append(f"zenoh is not up: {zt.error or 'not opened yet'}")
        return problems

    @app.get("/healthz", summary="liveness (no side effects)", response_model=None)
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get(
        "/readyz",
        summary="200 once every model is loaded (and Zenoh is up when enabled), else 503",
        response_model=None,
    )
    async def readyz() -> Response | dict[str, Any]:
        problems = ready_problems()
        detail = {**registry.summary(), "zenoh": None if zt is None else {"up": zt.up, "error": zt.error}}
        if zenoh_warning and detail["zenoh"] is not None:
            detail["zenoh"]["warning"] = zenoh_warning
        if problems:
            return _error(ApiError("not_ready", "; ".join(problems), detail), "json")
        return {"ready": True, **detail}

    @app.get("/v1/models", summary="the bundles served", response_model=None)
    async def list_models() -> dict[str, Any]:
        return {**registry.summary(), "models": [service.model_info(e, s) for e in registry.entries.values()]}

    @app.get("/v1/models/{name}", summary="one bundle's spec and metadata", response_model=None)
    async def model_info(name: str) -> dict | Response:
        try:
            return service.model_info(registry.get(name), s)
        except ApiError as e:
            return _error(e, "json")

    async def predict(headers: Headers, stream: AsyncIterator[bytes], name: str | None) -> Response:
        t0 = time.perf_counter()
        ctype = _content_type(headers)
        fmt = _fmt(ctype, headers.get("accept", ""))
        model_label, rid = "_unknown", None
        try:
            service.check_key(headers, s.api_key, "API")
            entry = registry.get(name)
            model_label = entry.name
            if ctype not in MSGPACK_TYPES and ctype != JSON:
                raise ApiError(
                    "unsupported_media_type", f"Content-Type {ctype!r} is not supported; send {MSGPACK} or {JSON}"
                )
            budget = s.request_timeout_ms
            if (h := headers.get(TIMEOUT_HEADER)) is not None:
                try:
                    asked = float(h)
                except ValueError:
                    raise bad_request(f"header X-DPAG-Timeout-Ms {h[:40]!r} is not a number") from None
                if not math.isfinite(asked) or asked < 0:
                    raise bad_request(f"header X-DPAG-Timeout-Ms {h[:40]!r} must be a finite number of ms >= 0")
                budget = min(budget, asked)
            deadline = time.monotonic() + budget / 1000.0
            body = await _read_body(headers, stream, s.max_body_bytes)
            # msgpack decodes at memory speed with its limits checked as it reads; JSON parsing of a large
            # body is slow Python work, so it runs off the event loop (health checks stay prompt)
            obj = (
                service.decode(body, fmt, s)
                if fmt == "msgpack"
                else await asyncio.to_thread(service.decode, body, fmt, s)
            )
            rid = service.early_request_id(obj)
            entry, job, fut = await service.submit_from_loop(registry, name, obj, "http", deadline)
            rid = job.request_id
            res = await service.wait(fut)
            resp = _encode(
                service.response(entry, job.request_id, job.obs_timestamp, res, t0),
                fmt,
                headers={"X-Request-ID": header_safe(rid)},
            )
            status = 200
        except ApiError as e:
            resp, status = _error(e, fmt, rid), e.status
        except asyncio.CancelledError:
            metrics.observe_request(model_label, "http", "cancelled", time.perf_counter() - t0)
            raise
        except ClientDisconnect:  # the client went away mid-body: nobody to answer, and not the server's fault
            dt = time.perf_counter() - t0
            metrics.observe_request(model_label, "http", CLIENT_CLOSED, dt)
            log.info("http predict model=%s: the client left mid-request (%.1f ms)", model_label, dt * 1e3)
            return Response(status_code=CLIENT_CLOSED)
        except Exception as e:  # noqa: BLE001 - a bug must still answer in the error shape
            log.exception("predict failed")
            resp, status = _error(ApiError("internal", f"internal error: {type(e).__name__}"), fmt, rid), 500
        dt = time.perf_counter() - t0
        metrics.observe_request(model_label, "http", status, dt)
        log.debug("http predict model=%s status=%d request_id=%s %.2f ms", model_label, status, rid, dt * 1000)
        return resp

    @app.post(
        "/v1/models/{name}/predict",
        summary="predict an action chunk with model {name}",
        openapi_extra=PREDICT_OPENAPI,
        response_class=Response,
    )
    async def predict_named(name: str, request: Request) -> Response:
        return await predict(request.headers, request.stream(), name)

    @app.post(
        "/v1/predict",
        summary="predict an action chunk with the default model",
        openapi_extra=PREDICT_OPENAPI,
        response_class=Response,
    )
    async def predict_default(request: Request) -> Response:
        return await predict(request.headers, request.stream(), None)

    @app.post(
        "/v1/admin/reload",
        summary="re-scan the models directory and swap atomically (admin key when set)",
        responses={401: err_doc("missing or wrong admin key")},
        response_model=None,
    )
    async def reload(request: Request) -> Response | dict:
        try:
            service.check_key(request.headers, s.admin_key or s.api_key, "admin")
        except ApiError as e:
            return _error(e, "json")

        def run() -> dict:
            with reload_lock:
                return registry.load()

        summ = await asyncio.to_thread(run)
        metrics.reloads.labels("ok" if not summ["errors"] else "with_errors").inc()
        log.info(
            "reload: models %s, errors %d", [f"{m['name']}/{m['version']}" for m in summ["models"]], len(summ["errors"])
        )
        return summ

    @app.get("/metrics", summary="Prometheus text format", response_class=Response)
    async def prom() -> Response:
        data, ctype = metrics.render()
        return Response(data, media_type=ctype)

    app.fast_predict = predict
