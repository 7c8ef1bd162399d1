"""Typed errors raised by every policy client (HTTP and Zenoh).

A client never lets a bare socket / zenoh error escape: it raises one of these.

- ``PolicyTimeout``      the request was sent and no answer came in time (read timeout, HTTP 504,
                         Zenoh query timeout). The request may have been executed: it is never resent.
- ``PolicyUnavailable``  no server could be reached or it refused to take work (connection refused,
                         dropped connection, HTTP 503 / not ready, no Zenoh queryable matched).
- ``PolicyRejected``     the server answered with an error about the request itself (HTTP 4xx: bad body,
                         auth, unknown model, body too large, content type, wrong keys/shapes/dtypes).
- ``PolicyServerError``  the server failed (HTTP 500, or an answer that is not a valid response).

Every error carries ``status`` (HTTP status or ``None``), ``code`` and ``message`` (the server's error
body of DESIGN §4 when there was one) and ``detail``.
"""

from __future__ import annotations

from typing import Any

#: every error code the server answers with, and its HTTP status (DESIGN.md §4); None: the web framework's own
#: refusals (a status of their own). Zenoh error replies carry the status in ``detail.status``.
ERROR_STATUS: dict[str, int | None] = {
    "bad_request": 400,
    "unauthorized": 401,
    "unknown_model": 404,
    "not_found": 404,
    "method_not_allowed": 405,
    "http_error": None,
    "payload_too_large": 413,
    "unsupported_media_type": 415,
    "invalid_request": 422,
    "non_finite_actions": 422,
    "internal": 500,
    "inference_failed": 500,
    "not_ready": 503,
    "queue_full": 503,
    "shutting_down": 503,
    "cancelled": 503,
    "deadline_exceeded": 504,
}


class PolicyError(Exception):
    """Base class of every error a policy client raises."""

    def __init__(
        self,
        message: str,
        *,
        code: str | None = None,
        status: int | None = None,
        detail: Any = None,
        retry_after_s: float | None = None,
    ):
        super().__init__(message)
        self.message = message
        self.code = code
        self.status = status
        self.detail = detail
        self.retry_after_s = retry_after_s

    def __str__(self) -> str:
        head = []
        if self.status is not None:
            head.append(str(self.status))
        if self.code:
            head.append(self.code)
        return f"[{' '.join(head)}] {self.message}" if head else self.message


class PolicyTimeout(PolicyError, TimeoutError):
    """No answer in time after the request was sent (it may have run on the server)."""


class PolicyUnavailable(PolicyError, ConnectionError):
    """The server could not be reached, or it is not ready / overloaded."""


class PolicyRejected(PolicyError, ValueError):
    """The server refused the request (4xx); ``code`` and ``message`` say why."""


class PolicyServerError(PolicyError):
    """The server failed (5xx other than 503/504) or sent something that is not a valid response."""


def error_from_body(status: int | None, body: Any, *, retry_after_s: float | None = None) -> PolicyError:
    """Build the typed error for an error answer. ``body`` is the decoded reply (or None / anything else)."""
    code = None
    message = None
    detail = None
    if isinstance(body, dict):
        err = body.get("error", body.get(b"error"))
        if isinstance(err, dict):
            code = err.get("code")
            message = err.get("message")
            detail = err.get("detail")
    code = None if code is None else str(code)
    if status is None and isinstance(detail, dict) and isinstance(detail.get("status"), int):
        status = detail["status"]  # Zenoh error replies carry the HTTP-equivalent status in detail
    if status is None and code is not None:
        status = ERROR_STATUS.get(code)  # the contract's status for the code
    if message is None:
        message = f"server answered status {status} without a DESIGN §4 error body"
    if status == 504:
        cls: type[PolicyError] = PolicyTimeout
    elif status == 503:
        cls = PolicyUnavailable
    elif status is not None and 400 <= status < 500:
        cls = PolicyRejected
    else:
        cls = PolicyServerError
    return cls(str(message), code=code, status=status, detail=detail, retry_after_s=retry_after_s)


def worth_another_replica(e: PolicyError) -> bool:
    """Whether a failover client resends the request to another replica: this one did not compute the answer or
    went away before sending it (unreachable, not ready, queue full, shutting down, cancelled, a connection lost),
    or something in between failed without our error body (a proxy's bare 5xx). A refusal of the request itself
    (4xx), a passed deadline (504 or the call's own) or a server error with our body is the same on every replica."""
    return isinstance(e, PolicyUnavailable) or (isinstance(e, PolicyServerError) and e.code is None)
