"""The one error type every transport turns into ``{"error": {"code", "message", "detail"?}}`` (DESIGN.md §4)."""

from __future__ import annotations

from typing import Any


class ApiError(Exception):
    """An answer other than a prediction: HTTP status (also the metrics label on Zenoh), code, message, detail."""

    def __init__(self, status: int, code: str, message: str, detail: Any = None, retry_after_s: int | None = None):
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.detail = detail
        self.retry_after_s = retry_after_s

    def body(self, request_id: str | None = None) -> dict:
        err: dict[str, Any] = {"code": self.code, "message": self.message}
        detail = (
            dict(self.detail)
            if isinstance(self.detail, dict)
            else ({} if self.detail is None else {"info": self.detail})
        )
        if request_id is not None:
            detail.setdefault("request_id", request_id)
        detail.setdefault("status", self.status)
        err["detail"] = detail
        return {"error": err}


MAX_ECHO = 64  # characters of a client's own text (a name, a model) that an error message repeats


def shown(text: str, limit: int = MAX_ECHO) -> str:
    """A client's text as an error repeats it: whole when short, else its start and its length."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def bad_request(message: str, **detail: Any) -> ApiError:
    return ApiError(400, "bad_request", message, detail or None)


def invalid(message: str, **detail: Any) -> ApiError:
    return ApiError(422, "invalid_request", message, detail or None)
