"""The openpi-compatible WebSocket (DESIGN.md §5): ``WS /`` (the default model) and ``WS /v1/models/{name}/ws``.

openpi-client's ``WebsocketClientPolicy`` connects unchanged:

* on connect the server sends the model info (the ``GET /v1/models/{name}`` map), msgpack in a binary frame;
* each binary frame from the robot is an observation dict, or a full predict request (a map with ``obs``),
  packed as openpi's ``msgpack_numpy`` packs it;
* each answer is the predict response in a binary frame, in order;
* an error is a text frame holding the DESIGN.md §4 error map as JSON. openpi-client raises a RuntimeError
  carrying that text: it never sees a traceback. The connection stays open for the next message;
* a refused handshake (wrong key, unknown model) is an HTTP answer to the upgrade with the error map.

Validation, limits, batching and metrics (transport label ``websocket``) are the HTTP predict's, through
:mod:`server.service`. The API key is accepted as ``Authorization: Api-Key <key>`` (openpi-client's scheme)
or ``Bearer <key>``.
"""

from __future__ import annotations

import json
import logging
import time

from fastapi import WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse

from client import wire
from server import service
from server.config import Settings
from server.errors import ApiError, bad_request
from server.metrics import Metrics
from server.registry import Registry

log = logging.getLogger("dpag.server")

TRANSPORT = "websocket"
KEY_SCHEMES = ("api-key", "bearer")


async def serve(ws: WebSocket, name: str | None, registry: Registry, metrics: Metrics, s: Settings) -> None:
    """One robot's connection, until it disconnects."""
    try:
        service.check_key(ws.headers, s.api_key, "API", KEY_SCHEMES)
        entry = registry.get(name)
    except ApiError as e:
        await ws.send_denial_response(JSONResponse(e.body(), status_code=e.status))
        return
    await ws.accept()
    await ws.send_bytes(wire.packb(service.model_info(entry, s)))
    while True:
        try:
            msg = await ws.receive()
        except WebSocketDisconnect:
            return
        if msg["type"] == "websocket.disconnect":
            return
        t0 = time.perf_counter()
        model_label, rid = "_unknown", None
        reply: bytes | str
        try:
            data = msg.get("bytes")
            if data is None:
                raise bad_request(
                    "send each observation as a binary msgpack frame (openpi-client's msgpack_numpy), not text",
                )
            obj = service.decode(data, "msgpack", s)
            if isinstance(obj, dict) and "obs" not in obj:
                obj = {"obs": obj}  # openpi-client sends the bare observation dict
            rid = service.early_request_id(obj)
            deadline = time.monotonic() + s.request_timeout_ms / 1000.0
            entry, job, fut = await service.submit_from_loop(registry, name, obj, TRANSPORT, deadline)
            model_label, rid = entry.name, job.request_id
            res = await service.wait(fut)
            reply = wire.packb(service.response(entry, job.request_id, job.obs_timestamp, res, t0))
            status = 200
        except ApiError as e:
            reply, status = json.dumps(e.body(rid)), e.status
        except Exception as e:  # noqa: BLE001 - a bug must still answer in the error shape
            log.exception("websocket predict failed")
            e = ApiError("internal", f"internal error: {type(e).__name__}")
            reply, status = json.dumps(e.body(rid)), 500
        try:
            await (ws.send_bytes(reply) if isinstance(reply, bytes) else ws.send_text(reply))
        except (WebSocketDisconnect, RuntimeError):
            return
        finally:
            metrics.observe_request(model_label, TRANSPORT, status, time.perf_counter() - t0)
