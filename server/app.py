"""``uvicorn server.app:app``: action-chunk prediction over HTTP and Zenoh on onnxruntime (DESIGN.md §4-§6, §9, §10).

``create_app(settings)`` builds an app; the module-level ``app`` reads ``DPAG_*`` from the environment.
Models load, and Zenoh opens, in the lifespan; on shutdown (uvicorn handles SIGINT/SIGTERM and first
finishes the HTTP requests in flight) Zenoh stops taking work, the batch queues are computed for up to
``DPAG_DRAIN_TIMEOUT_S`` and whatever is left is refused with 503, then the Zenoh session closes.

The bind address is uvicorn's: ``uvicorn server.app:app --host 0.0.0.0`` (uvicorn's default is 127.0.0.1);
``DPAG_HOST`` / ``DPAG_PORT`` are read only by ``python -m server``.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import WebSocket

import client
from client import jpeg
from server import zenoh_config
from server.config import Settings
from server.http_transport import PolicyApp, add_routes
from server.malloc import return_large_blocks_to_the_os
from server.metrics import Metrics
from server.openapi import WIRE_DOC
from server.registry import Registry
from server.runtime import cuda_refusal
from server.websocket_transport import serve as serve_websocket
from server.zenoh_transport import ZenohTransport

log = logging.getLogger("dpag.server")

ZENOH_OPEN_WARNING = (
    "DPAG_API_KEY protects HTTP only: Zenoh predict is open to any peer that reaches its "
    "endpoint, because the Zenoh config sets no authentication (transport.auth.usrpwd or mutual TLS)"
)


def _setup_logging(level: str) -> None:
    log.setLevel(level.upper())
    if not log.handlers and not logging.getLogger().handlers:
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        log.addHandler(h)
        log.propagate = False


# OpenCV's decode limit (client.jpeg.limit_decode_pixels): the largest frame a served spec takes, and at least this,
# so that models reloaded later with larger cameras still decode (a 2048 x 2048 RGB frame is 12.6 MB)
MIN_DECODE_PIXEL_LIMIT = 2048 * 2048


def spec_pixels(bundle) -> int:
    """The largest frame, in pixels, that a bundle's image keys take."""
    return max([s["shape"][0] * s["shape"][1] for s in bundle.obs_spec.values() if s["image"]] or [0])


def create_app(settings: Settings | None = None) -> PolicyApp:
    s = settings or Settings.from_env()
    metrics = Metrics(s.server_id)
    registry = Registry(s, metrics)
    zt = ZenohTransport(s, registry, metrics) if s.zenoh else None
    zenoh_access = zenoh_config.access(zenoh_config.make_config(s)) if s.zenoh else None
    zenoh_open_despite_key = bool(zenoh_access and s.api_key and zenoh_access.authentication is None)

    @asynccontextmanager
    async def lifespan(app: PolicyApp) -> AsyncIterator[None]:
        _setup_logging(s.log_level)
        return_large_blocks_to_the_os()
        for refused in (
            zenoh_access is not None and zenoh_config.refusal(s, zenoh_access),
            s.runtime == "cuda" and cuda_refusal(),
        ):
            if refused:
                log.error("%s", refused)
                raise SystemExit(refused)
        await asyncio.to_thread(registry.load)
        pixel_limit = max([MIN_DECODE_PIXEL_LIMIT, *(spec_pixels(e.bundle) for e in registry.entries.values())])
        pixel_limit_set = jpeg.limit_decode_pixels(pixel_limit)
        if zt is not None:
            await asyncio.to_thread(zt.open)
            registry.listeners.append(zt.sync)
        summ = registry.summary()
        models = ", ".join(f"{m['name']}/{m['version']}" for m in summ["models"]) or "none"
        zenoh_txt = (
            (
                f"zenoh {'up' if zt.up else 'FAILED: ' + str(zt.error)} (prefix {s.zenoh_prefix}, "
                f"server_id {s.server_id}, config {s.zenoh_config or 'built-in loopback peer'})"
            )
            if zt
            else "zenoh off"
        )
        admin_txt = "ON" if s.admin_key else ("ON (the API key)" if s.api_key else "OFF (open)")
        log.info(
            "dpag server: models [%s] from %s, default %s; transports: http, %s; HTTP predict auth %s, admin "
            "auth %s; batching max %d / %.1f ms, queue %d",
            models,
            s.models_dir,
            summ["default_model"],
            zenoh_txt,
            "ON" if s.api_key else "OFF (open)",
            admin_txt,
            s.max_batch_size,
            s.max_queue_delay_ms,
            s.queue_capacity,
        )
        if zenoh_open_despite_key:
            log.warning("WARNING: %s", ZENOH_OPEN_WARNING)
        if zenoh_access is not None and zenoh_access.open_to_the_network and s.zenoh_allow_unauthenticated:
            log.warning(
                "Zenoh is open without authentication on %s (DPAG_ZENOH_ALLOW_UNAUTHENTICATED=1): any host that "
                "reaches it can query and stream observations",
                ", ".join(zenoh_access.exposed),
            )
        log.info(
            "JPEG frames: OpenCV decodes at most %d pixels a frame%s",
            pixel_limit,
            "" if pixel_limit_set else " (not applied: OpenCV was imported before the server started)",
        )
        for err in summ["errors"]:
            log.warning("model load problem: %s", err)
        try:
            yield
        finally:
            t0 = time.monotonic()
            if zt is not None:
                zt.stop_intake()
            await asyncio.to_thread(registry.close, s.drain_timeout_s)
            if zt is not None:
                await asyncio.to_thread(zt.close)
            log.info("dpag server stopped in %.2f s", time.monotonic() - t0)

    app = PolicyApp(
        title="DP-AG policy server",
        version=client.__version__,
        description="Action-chunk prediction for Action-Guided Diffusion Policy bundles on onnxruntime. " + WIRE_DOC,
        lifespan=lifespan,
    )
    app.state.settings, app.state.registry, app.state.metrics, app.state.zenoh = s, registry, metrics, zt

    add_routes(app, s, registry, metrics, zt, ZENOH_OPEN_WARNING if zenoh_open_despite_key else None)

    @app.websocket("/")
    async def websocket_default(websocket: WebSocket) -> None:
        """openpi-compatible WebSocket for the default model (server.websocket_transport)."""
        await serve_websocket(websocket, None, registry, metrics, s)

    @app.websocket("/v1/models/{name}/ws")
    async def websocket_named(websocket: WebSocket, name: str) -> None:
        await serve_websocket(websocket, name, registry, metrics, s)

    return app


app = create_app()
