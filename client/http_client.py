"""PolicyClient: the policy server over HTTP (DESIGN §4-§5), standard library only (``http.client``).

One kept-alive connection per client (calls are serialised by a lock; use one client per thread for
parallel requests). Retries are bounded (``max_retries``, exponential backoff, and never past the call's
``timeout_s`` deadline) and only where the request cannot have been executed:

* the connection could not be opened (refused, reset or timed out while connecting): nothing was sent;
* a kept-alive connection the server already closed is detected *before* sending and reopened;
* HTTP 503 with ``Retry-After`` (queue full: the server did not compute it) is retried after that delay.

With ``failover=True`` a predict whose answer was lost on the way (a dropped connection, a proxy's bare 5xx:
Ray Serve's when the replica computing it died) or that the server did not compute (503) is resent with the same
request id and seed (``client.errors.worth_another_replica``), until ``timeout_s``; behind a Ray Serve proxy the
resend reaches a live replica. The caller sees one answer.

Otherwise a request that was sent is never resent for a predict: a read timeout or a dropped connection after
sending raises ``PolicyTimeout`` / ``PolicyUnavailable``, and 504 raises ``PolicyTimeout``. GET requests
(``info``, ``health``) have no side effects and are also retried after a connection lost mid-way.
"""

from __future__ import annotations

import http.client
import json
import select
import socket
import threading
import time
from typing import Any
from urllib.parse import quote, urlsplit

from . import wire
from .base import BasePolicyClient
from .errors import (
    PolicyError,
    PolicyServerError,
    PolicyTimeout,
    PolicyUnavailable,
    error_from_body,
    worth_another_replica,
)
from .protocol import MSGPACK, TIMEOUT_HEADER
from .stats import LatencyStats, Timing


class PolicyClient(BasePolicyClient):
    """``predict(obs) -> np.ndarray (horizon, action_dim)`` against ``uvicorn server.app:app``.

    url: ``http://host:port`` (an optional path prefix is kept). model: the model name
    (``None``: the server's default model, ``POST /v1/predict``). api_key: sent as
    ``Authorization: Bearer <key>``. timeout_s: deadline of one call, retries included; predict requests
    carry the time left in ``X-DPAG-Timeout-Ms`` so the server does not compute answers that come too late.
    failover: resend a predict whose answer was lost (module docstring).
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        model: str | None = None,
        api_key: str | None = None,
        timeout_s: float = 5.0,
        *,
        max_retries: int = 3,
        backoff_s: tuple[float, float] = (0.05, 0.5),
        stats_window: int = 1000,
        jpeg_quality: int | dict[str, int] | None = None,
        failover: bool = False,
    ):
        self.jpeg_quality = jpeg_quality
        self.failover = failover
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"url must look like http://host:port, got {url!r}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self.url = url
        self.model = model
        self.api_key = api_key
        self.timeout_s = float(timeout_s)
        self.max_retries = int(max_retries)
        self.backoff_s = (float(backoff_s[0]), float(backoff_s[1]))
        self._https = parts.scheme == "https"
        self._host = parts.hostname
        self._port = parts.port or (443 if self._https else 80)
        self._base = parts.path.rstrip("/")
        self._conn: http.client.HTTPConnection | None = None
        self._lock = threading.Lock()
        self.stats = LatencyStats(stats_window)
        self.last_timing: Timing | None = None
        self.last_response: dict | None = None
        self.attempts = 0  # requests put on the wire or tried, retries included (for diagnostics)

    # ------------------------------------------------------------------ transport
    def _exchange(self, req: dict) -> tuple[Any, float]:
        path = f"/v1/models/{quote(self.model, safe='')}/predict" if self.model else "/v1/predict"
        body = wire.packb(req)
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                status, headers, data, rtt = self._call("POST", path, body, idempotent=False, deadline=deadline)
                reply = _decode(status, headers, data)
                if status != 200:
                    raise error_from_body(status, reply, retry_after_s=_retry_after(headers))
                return reply, rtt
            except PolicyError as e:
                pause = self.backoff_s[0] if e.retry_after_s is None else e.retry_after_s
                if not (self.failover and worth_another_replica(e)) or time.monotonic() + pause >= deadline:
                    raise
                self.resent += 1
                time.sleep(pause)

    def info(self) -> dict:
        """The model's metadata (``GET /v1/models/{name}``; without a model name, ``GET /v1/models``)."""
        path = f"/v1/models/{quote(self.model, safe='')}" if self.model else "/v1/models"
        status, headers, data, _ = self._call("GET", path, None, idempotent=True)
        reply = _decode(status, headers, data)
        if status != 200:
            raise error_from_body(status, reply, retry_after_s=_retry_after(headers))
        return reply

    def health(self) -> dict:
        """``{"live": bool, "ready": bool, "readyz": <body>}`` from /healthz and /readyz.

        Raises ``PolicyUnavailable`` when the server cannot be reached at all.
        """
        s1, h1, d1, _ = self._call("GET", "/healthz", None, idempotent=True)
        s2, h2, d2, _ = self._call("GET", "/readyz", None, idempotent=True)
        try:
            body = _decode(s2, h2, d2)
        except PolicyServerError:
            body = None
        return {"live": s1 == 200, "ready": s2 == 200, "readyz": body}

    def close(self) -> None:
        with self._lock:
            self._drop()

    def _headers(self, has_body: bool, left_s: float) -> dict:
        h = {"Accept": MSGPACK, "Connection": "keep-alive"}
        if has_body:
            h["Content-Type"] = MSGPACK
            # our deadline: the server answers 504 instead of computing a chunk nobody waits for any more
            h[TIMEOUT_HEADER] = str(max(int(left_s * 1e3), 1))
        if self.api_key:
            h["Authorization"] = f"Bearer {self.api_key}"
        return h

    def _drop(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None

    def _connected(self, timeout: float) -> http.client.HTTPConnection:
        """The kept-alive connection, reopened if absent or closed by the server; raises OSError to connect."""
        if self._conn is not None and self._conn.sock is not None:
            try:  # readable while idle = the server closed it (EOF) or sent garbage: do not reuse
                readable, _, _ = select.select([self._conn.sock], [], [], 0)
            except (OSError, ValueError):
                readable = [True]
            if not readable:
                return self._conn
            self._drop()
        self._drop()
        cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
        conn = cls(self._host, self._port, timeout=timeout)
        conn.connect()
        conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        return conn

    def _call(self, method: str, path: str, body: bytes | None, *, idempotent: bool, deadline: float | None = None):
        """One request with the retry rules of the module docstring; returns (status, headers, data, rtt_s)."""
        url_path = self._base + path
        deadline = time.monotonic() + self.timeout_s if deadline is None else deadline
        backoff = self.backoff_s[0]
        last: PolicyError | None = None
        with self._lock:
            for attempt in range(self.max_retries + 1):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                if attempt:
                    # the server's Retry-After when it gave one, else our own bounded backoff
                    pause = backoff if last is None or last.retry_after_s is None else last.retry_after_s
                    if pause >= left:
                        break
                    time.sleep(pause)
                    backoff = min(backoff * 2, self.backoff_s[1])
                    left = deadline - time.monotonic()
                self.attempts += 1
                # -- connect phase: a failure here means no byte of the request was sent -> retryable
                try:
                    conn = self._connected(left)
                except OSError as e:
                    self._drop()
                    last = PolicyUnavailable(
                        f"cannot connect to {self._host}:{self._port}: {_oserr(e)}", code="unreachable"
                    )
                    continue
                # -- send + receive phase: the request may execute from here on
                t0 = time.perf_counter()
                try:
                    left = max(deadline - time.monotonic(), 1e-3)
                    conn.sock.settimeout(left)
                    conn.request(method, url_path, body=body, headers=self._headers(body is not None, left))
                    resp = conn.getresponse()
                    data = resp.read()
                except (TimeoutError, socket.timeout) as e:  # one class from Python 3.10 on, two before
                    self._drop()
                    err: PolicyError = PolicyTimeout(
                        f"no answer from {self.url}{url_path} within {self.timeout_s:.3f} s "
                        f"after sending ({_oserr(e)}); not resent",
                        code="client_timeout",
                    )
                    if idempotent:
                        last = err
                        continue
                    raise err from None
                except (OSError, http.client.HTTPException) as e:
                    self._drop()
                    err = PolicyUnavailable(
                        f"connection to {self.url} lost after sending {method} {url_path}: "
                        f"{_oserr(e)}" + ("" if idempotent else "; not resent (it may have run)"),
                        code="connection_lost",
                    )
                    if idempotent:
                        last = err
                        continue
                    raise err from None
                rtt = time.perf_counter() - t0
                headers = {k.lower(): v for k, v in resp.getheaders()}
                if resp.will_close:
                    self._drop()
                if resp.status == 503 and _retry_after(headers) is not None:
                    # Queue full: the server refused the work before computing it -> safe to retry later.
                    reply = _decode_quiet(resp.status, headers, data)
                    last = error_from_body(503, reply, retry_after_s=_retry_after(headers))
                    continue
                return resp.status, headers, data, rtt
        if last is None:
            last = PolicyTimeout(
                f"deadline of {self.timeout_s:.3f} s passed before {method} {url_path} was sent", code="client_timeout"
            )
        raise last


def _decode(status: int, headers: dict, data: bytes) -> Any:
    ctype = headers.get("content-type", "").split(";")[0].strip().lower()
    try:
        if ctype == MSGPACK:
            return wire.unpackb(data)
        if ctype == "application/json" or ctype.endswith("+json"):
            return json.loads(data)
    except (wire.WireError, ValueError) as e:
        raise PolicyServerError(
            f"undecodable {ctype} reply with status {status}: {e}", status=status, code="bad_response"
        ) from None
    if status != 200:
        return None  # a non-DESIGN error body (e.g. a proxy's text page): error_from_body names the status
    raise PolicyServerError(
        f"reply with status {status} has unexpected content type {ctype!r}", status=status, code="bad_response"
    )


def _decode_quiet(status, headers, data):
    try:
        return _decode(status, headers, data)
    except PolicyServerError:
        return None


def _retry_after(headers: dict) -> float | None:
    v = headers.get("retry-after")
    if v is None:
        return None
    try:
        return max(float(v), 0.0)
    except ValueError:
        return None


def _oserr(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
