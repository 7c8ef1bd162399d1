"""The predict route's OpenAPI document, generated from the contract's field tables (``client.protocol``
``REQUEST_FIELDS`` and ``RESPONSE_FIELDS``) and its error codes (``client.errors.ERROR_STATUS``)."""

from __future__ import annotations

from typing import Any

from client.errors import ERROR_STATUS
from client.protocol import MSGPACK, REQUEST_FIELDS, RESPONSE_FIELDS, Field

JSON = "application/json"

WIRE_DOC = (
    "Body `application/msgpack` (openpi-client msgpack_numpy layout: an array is the map "
    '`{"__ndarray__": true, "data": <raw C-order bytes>, "dtype": "<f4" | "|u1" | ..., "shape": [...]}` '
    "with binary keys) or `application/json` (arrays as nested lists, converted to the spec dtype). "
    "`obs` maps every key of the model's `obs_spec` to an array of shape `(n_obs_steps, *shape)` and the spec's dtype. "
    "The response comes in the request's content type. Optional header `X-DPAG-Timeout-Ms`: the request's "
    "deadline (the server's `DPAG_REQUEST_TIMEOUT_MS` applies too); a request still queued at its deadline gets 504."
)

ARRAY_SCHEMA: dict[str, Any] = {
    "description": "msgpack: an ndarray map; JSON: nested lists",
    "oneOf": [
        {"type": "array", "items": {}},
        {
            "type": "object",
            "properties": {
                "__ndarray__": {"type": "boolean"},
                "data": {"type": "string", "format": "binary"},
                "dtype": {"type": "string"},
                "shape": {"type": "array", "items": {"type": "integer"}},
            },
        },
    ],
}


def field_schema(f: Field) -> dict:
    if f.kind == "array":
        return dict(ARRAY_SCHEMA, description=f.description)
    if f.kind == "array map":
        return {"type": "object", "additionalProperties": ARRAY_SCHEMA, "description": f.description}
    out: dict[str, Any] = {"type": f.kind, "description": f.description}
    if f.minimum is not None:
        out["minimum"] = f.minimum
    if f.max_length is not None:
        out["maxLength"] = f.max_length
    return out


def object_schema(fields: tuple[Field, ...], closed: bool) -> dict:
    out: dict[str, Any] = {
        "type": "object",
        "required": [f.name for f in fields if f.required],
        "properties": {f.name: field_schema(f) for f in fields},
    }
    if closed:
        out["additionalProperties"] = False
    return out


ERROR_SCHEMA = {
    "type": "object",
    "properties": {
        "error": {
            "type": "object",
            "required": ["code", "message"],
            "properties": {
                "code": {"type": "string", "enum": sorted(ERROR_STATUS)},
                "message": {"type": "string"},
                "detail": {"type": "object"},
            },
        }
    },
}


def err_doc(desc: str) -> dict:
    return {"description": desc, "content": {JSON: {"schema": ERROR_SCHEMA}, MSGPACK: {"schema": ERROR_SCHEMA}}}


def _codes(status: int) -> str:
    return ", ".join(sorted(c for c, s in ERROR_STATUS.items() if s == status))


_REQUEST = object_schema(REQUEST_FIELDS, closed=True)
_RESPONSE = object_schema(RESPONSE_FIELDS, closed=False)
_ERROR_WHEN = {
    400: "undecodable body",
    401: "missing or wrong API key",
    404: "unknown model",
    413: "body over DPAG_MAX_BODY_BYTES",
    415: "content type other than msgpack or JSON",
    422: "wrong keys, shapes, dtypes, non-finite values, bad seed or num_inference_steps",
    503: "queue full (Retry-After), not ready or shutting down",
    504: "deadline passed before computing",
}
PREDICT_OPENAPI = {
    "requestBody": {
        "required": True,
        "description": WIRE_DOC,
        "content": {MSGPACK: {"schema": _REQUEST}, JSON: {"schema": _REQUEST}},
    },
    "responses": {
        "200": {
            "description": "the action chunk",
            "content": {MSGPACK: {"schema": _RESPONSE}, JSON: {"schema": _RESPONSE}},
        },
        **{str(st): err_doc(f"{when} ({_codes(st)})") for st, when in _ERROR_WHEN.items()},
    },
}
