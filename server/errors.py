"""The one error type every transport turns into ``{"error": {"code", "message", "detail"?}}`` (DESIGN.md §4)."""

from __future__ import annotations

from typing import Any

from client.errors import ERROR_STATUS


class ApiError(Exception):
    """An answer other than a prediction: code, message, detail, and the code's HTTP status
    (``client.errors.ERROR_STATUS``; also the metrics label on Zenoh). ``status`` is given only for
    ``http_error``, the web framework's own refusals."""

    def __init__(
        self,
        code: str,
        message: str,
        detail: Any = None,
        retry_after_s: int | None = None,
        *,
        status: int | None = None,
    ):
        super().__init__(message)
        if code not in ERROR_STATUS or (status is None) == (ERROR_STATUS[code] is None):
            raise ValueError(f"error code {code!r} with status {status}: not in client.errors.ERROR_STATUS")
        self.status: int = status if status is not None else ERROR_STATUS[code]  # type: ignore[assignment]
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
    return ApiError("bad_request", message, detail or None)


def invalid(message: str, **detail: Any) -> ApiError:
    return ApiError("invalid_request", message, detail or None)
