"""What every transport shares: request validation against the obs spec, queuing, and the response map.

A predict request (DESIGN.md §4) is ``{"obs": {key: array}, "request_id"?, "obs_timestamp"?, "seed"?,
"num_inference_steps"?, "prefix_actions"?}``; arrays are numpy arrays (msgpack) or nested lists (JSON), converted to the
spec dtype.  Every problem is an :class:`~server.errors.ApiError` (422 for content, naming the key, what
was expected and what came).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import math
import secrets
import time
from collections.abc import Mapping
from concurrent.futures import Future
from typing import Any

import numpy as np

from client import jpeg, protocol, wire
from client.protocol import rows_from_newest
from server.batcher import Job, Result
from server.config import Settings
from server.errors import ApiError, bad_request, invalid, shown
from server.registry import ModelEntry, Registry

REQUEST_FIELDS = tuple(f.name for f in protocol.REQUEST_FIELDS)
MAX_SEED = 2**64 - 1
MAX_NORMALIZED_OBS = 1e6  # normalised units: the training data spans [-1, 1]


MAX_LISTED = 16  # names an error message lists before "... and N more" (error bodies stay a few KB)


def _few(names: list[str]) -> list[str]:
    names = [shown(n) for n in names]
    return names if len(names) <= MAX_LISTED else names[:MAX_LISTED] + [f"... and {len(names) - MAX_LISTED} more"]


def check_key(headers: Mapping[str, str], key: str | None, what: str, schemes: tuple[str, ...] = ("bearer",)) -> None:
    """Refuse (401) a request whose ``Authorization`` header does not carry ``key`` under one of ``schemes``
    (lower case; the WebSocket also takes openpi-client's ``Api-Key``). No key configured: open."""
    if key is None:
        return
    scheme, _, token = headers.get("authorization", "").partition(" ")
    if scheme.lower() not in schemes or not token:
        shown = " or ".join(f"'Authorization: {s.title()} <key>'" for s in schemes)
        raise ApiError("unauthorized", f"missing {what} key: send {shown}")
    if not hmac.compare_digest(token.strip().encode(), key.encode()):
        raise ApiError("unauthorized", f"wrong {what} key")


def refuse_oversized(n_bytes: int, s: Settings) -> None:
    """413 for a body or message of ``n_bytes`` over the body limit (checked before it is copied, where possible)."""
    if n_bytes > s.max_body_bytes:
        raise ApiError(
            "payload_too_large",
            f"body is {n_bytes} bytes, over the limit of {s.max_body_bytes} bytes",
            {"limit": s.max_body_bytes},
        )


def decode(body: bytes, fmt: str, s: Settings) -> Any:
    """A request body or message (``fmt`` "msgpack" or "json") within the configured limits; 400/413 otherwise."""
    if not body:
        raise bad_request("empty body")
    refuse_oversized(len(body), s)
    if fmt == "msgpack":
        try:
            return wire.unpackb(
                body, max_bytes=s.max_body_bytes, max_arrays=s.max_arrays, max_array_bytes=s.max_array_bytes
            )
        except wire.WireError as e:
            raise bad_request(f"undecodable msgpack body: {e}") from None
    try:
        return json.loads(body, object_pairs_hook=_bounded_object)
    except (ValueError, RecursionError) as e:
        raise bad_request(f"undecodable JSON body: {str(e)[:200]}") from None


def _bounded_object(pairs: list) -> dict:
    if len(pairs) > wire.MAX_MAP_LEN:
        raise ValueError(f"a JSON object has {len(pairs)} keys, over the limit of {wire.MAX_MAP_LEN}")
    return dict(pairs)


def _describe(v: Any) -> str:
    if isinstance(v, np.ndarray):
        return f"array of dtype {v.dtype} and shape {list(v.shape)}"
    return type(v).__name__


def _as_int(v: Any) -> int | None:
    if isinstance(v, (bool, np.bool_)):
        return None
    if isinstance(v, (int, np.integer)):
        return int(v)
    return None


def _from_jpeg(key: str, value: Any, shape: tuple[int, ...]) -> Any:
    """An image key sent as JPEG frames (``client.jpeg``), decoded to the raw array; any other value unchanged."""
    if not jpeg.is_jpeg(value):
        return value
    try:
        return jpeg.decode(value, shape)
    except ValueError as e:
        raise invalid(f"obs[{key!r}]: {e}", key=key, expected={"dtype": "uint8", "shape": list(shape)}) from None


def _to_array(key: str, value: Any, dtype: np.dtype, want: tuple[int, ...]) -> np.ndarray:
    if isinstance(value, np.ndarray):
        arr = value
        if arr.dtype != dtype:
            raise invalid(
                f"obs[{key!r}]: expected dtype {dtype}, got {arr.dtype}",
                key=key,
                expected={"dtype": str(dtype), "shape": list(want)},
                got={"dtype": str(arr.dtype), "shape": list(arr.shape)},
            )
    elif isinstance(value, list):
        try:
            arr = np.asarray(value)
        except (ValueError, TypeError, OverflowError, RecursionError) as e:
            raise invalid(
                f"obs[{key!r}]: not a rectangular array of numbers ({str(e)[:120]}); expected shape {list(want)}",
                key=key,
                expected={"dtype": str(dtype), "shape": list(want)},
            ) from None
        if arr.dtype.kind not in "iuf":
            raise invalid(
                f"obs[{key!r}]: expected numbers of dtype {dtype} and shape {list(want)}, got elements of "
                f"kind {arr.dtype} (shape {list(arr.shape)})",
                key=key,
                expected={"dtype": str(dtype), "shape": list(want)},
            )
        if dtype == np.uint8:
            if arr.size and (arr.dtype.kind == "f" or arr.min() < 0 or arr.max() > 255):
                raise invalid(
                    f"obs[{key!r}]: expected integers in [0, 255] (uint8), got "
                    f"{'non-integer values' if arr.dtype.kind == 'f' else 'values out of range'}",
                    key=key,
                    expected={"dtype": "uint8", "shape": list(want)},
                )
        with np.errstate(over="ignore", invalid="ignore"):
            arr = arr.astype(dtype)
    else:
        raise invalid(
            f"obs[{key!r}]: expected an array of dtype {dtype} and shape {list(want)}, got {_describe(value)}",
            key=key,
            expected={"dtype": str(dtype), "shape": list(want)},
        )
    if arr.shape != want:
        raise invalid(
            f"obs[{key!r}]: expected shape {list(want)} (n_obs_steps, *shape), got {list(arr.shape)}",
            key=key,
            expected={"dtype": str(dtype), "shape": list(want)},
            got={"dtype": str(arr.dtype), "shape": list(arr.shape)},
        )
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise invalid(f"obs[{key!r}]: {bad} non-finite value(s) (NaN or inf); all values must be finite", key=key)
    return np.ascontiguousarray(arr)


def _check_in_range(key: str, arr: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> None:
    """Refuse a low-dim observation whose normalised value would overflow the network (NaN actions otherwise)."""
    x = arr.reshape(arr.shape[0], -1).astype(np.float64) * scale + offset
    worst = float(np.abs(x).max()) if x.size else 0.0
    if worst > MAX_NORMALIZED_OBS:
        raise invalid(
            f"obs[{key!r}]: a value normalises to {worst:.3g}, beyond +-{MAX_NORMALIZED_OBS:g} (the "
            "training data spans +-1); the network would overflow",
            key=key,
            limit=MAX_NORMALIZED_OBS,
        )


def valid_request_id(rid: Any) -> bool:
    return isinstance(rid, str) and 0 < len(rid) <= protocol.MAX_REQUEST_ID and rid.isprintable()


def early_request_id(obj: Any) -> str | None:
    """The id an error reply echoes when the request fails before it is validated: the request's own id when it
    is a valid one, else none (a 100 kB id is not repeated back)."""
    rid = obj.get("request_id") if isinstance(obj, dict) else None
    return rid if valid_request_id(rid) else None


def build_job(
    obj: Any, entry: ModelEntry, transport: str, deadline: float, *, extra_fields: tuple[str, ...] = ()
) -> Job:
    """Validate one decoded request against ``entry``'s spec; raise ApiError naming the problem."""
    b = entry.bundle
    if not isinstance(obj, dict):
        raise invalid(f"the request must be a map with an 'obs' field, got {_describe(obj)}")
    unknown = _few(sorted(str(k) for k in obj if k not in REQUEST_FIELDS and k not in extra_fields))
    if unknown:
        raise invalid(f"unknown request field(s) {unknown}; allowed: {list(REQUEST_FIELDS)}", fields=unknown)
    rid = obj.get("request_id")
    if rid is None:
        rid = secrets.token_hex(16)
    elif not valid_request_id(rid):
        what = (
            _describe(rid)
            if not isinstance(rid, str)
            else f"{len(rid)} characters"
            if not 0 < len(rid) <= protocol.MAX_REQUEST_ID
            else "a control character"
        )
        raise invalid(f"request_id must be a string of 1..{protocol.MAX_REQUEST_ID} printable characters, got {what}")
    obs = obj.get("obs")
    if not isinstance(obs, dict):
        raise invalid(
            f"field 'obs' must be a map of observation key -> array, got "
            f"{'nothing' if obs is None else _describe(obs)}",
            expected=sorted(b.obs_spec),
        )
    spec = b.obs_spec
    missing = _few(sorted(k for k in spec if k not in obs))
    extra = _few(sorted(str(k) for k in obs if k not in spec))
    if missing or extra:
        parts = ([f"missing key(s) {missing}"] if missing else []) + ([f"unexpected key(s) {extra}"] if extra else [])
        raise invalid(
            f"obs: {' and '.join(parts)}; model {b.name!r} expects {sorted(spec)}",
            missing=missing,
            unexpected=extra,
            expected=sorted(spec),
        )
    arrays = {
        k: _to_array(
            k,
            _from_jpeg(k, obs[k], (b.n_obs_steps, *s["shape"])) if s["image"] else obs[k],
            np.dtype(s["dtype"]),
            (b.n_obs_steps, *s["shape"]),
        )
        for k, s in spec.items()
    }
    for k, (scale, offset) in b.obs_limits.items():
        _check_in_range(k, arrays[k], scale, offset)
    seed = obj.get("seed")
    if seed is None:
        seed = secrets.randbits(63)
    else:
        s = _as_int(seed)
        if s is None or not 0 <= s <= MAX_SEED:
            raise invalid(
                f"seed must be an integer in [0, 2**64 - 1], got {seed!r:.40}"
                if s is not None
                else f"seed must be an integer, got {_describe(seed)}"
            )
        seed = s
    steps = obj.get("num_inference_steps")
    if steps is None:
        steps = b.default_steps
    else:
        n = _as_int(steps)
        if n is None or not 1 <= n <= b.max_steps:
            raise invalid(
                f"num_inference_steps must be an integer in [1, {b.max_steps}], got {steps!r:.40}"
                if n is not None
                else f"num_inference_steps must be an integer in [1, {b.max_steps}], got {_describe(steps)}",
                expected=[1, b.max_steps],
            )
        steps = n
    ts = obj.get("obs_timestamp")
    if ts is not None:
        if (
            isinstance(ts, (bool, np.bool_))
            or not isinstance(ts, (int, float, np.integer, np.floating))
            or not math.isfinite(float(ts))
        ):
            raise invalid(f"obs_timestamp must be a finite number, got {ts!r:.40}")
        ts = float(ts)
    prefix = obj.get("prefix_actions")
    if prefix is not None:
        prefix = _prefix(prefix, b)
    return Job(
        obs=arrays,
        seed=seed,
        num_steps=steps,
        request_id=rid,
        transport=transport,
        deadline=deadline,
        obs_timestamp=ts,
        prefix=prefix,
    )


def _prefix(value: Any, b) -> np.ndarray:
    """``prefix_actions`` checked against the model: float (d, action_dim), d within the chunk, finite, and
    inside what the action normaliser can represent."""
    limit = rows_from_newest(b.horizon, b.n_obs_steps)
    want = f"(d, {b.action_dim}) with 0 <= d <= {limit}"
    expected = {"shape": ["d", b.action_dim], "max_d": limit}
    if isinstance(value, list):
        try:
            value = np.asarray(value, dtype=np.float64) if value else np.zeros((0, b.action_dim))
        except (ValueError, TypeError, OverflowError, RecursionError):
            raise invalid(
                f"prefix_actions: not a rectangular array of numbers; expected {want}",
                key="prefix_actions",
                expected=expected,
            ) from None
    if not isinstance(value, np.ndarray) or value.dtype.kind not in "iuf":
        raise invalid(
            f"prefix_actions: expected a float array {want}, got {_describe(value)}",
            key="prefix_actions",
            expected=expected,
        )
    if value.ndim != 2 or value.shape[1] != b.action_dim or value.shape[0] > limit:
        raise invalid(
            f"prefix_actions: expected shape {want}, got {list(value.shape)}",
            key="prefix_actions",
            expected=expected,
            got={"shape": list(value.shape)},
        )
    with np.errstate(over="ignore", invalid="ignore"):
        prefix = value.astype(np.float32)
    if not np.isfinite(prefix).all():
        raise invalid(
            "prefix_actions: non-finite value(s) (NaN, inf, or beyond float32); all must be finite",
            key="prefix_actions",
        )
    scale, offset = b.action_limits
    worst = float(np.abs(prefix * scale + offset).max()) if prefix.size else 0.0
    if worst > MAX_NORMALIZED_OBS:
        raise invalid(
            f"prefix_actions: a value normalises to {worst:.3g}, beyond +-{MAX_NORMALIZED_OBS:g} (the "
            "demonstrated actions span +-1)",
            key="prefix_actions",
            limit=MAX_NORMALIZED_OBS,
        )
    return np.ascontiguousarray(prefix)


def carries_jpeg(obj: Any) -> bool:
    """Whether a decoded request holds JPEG frames, whose decoding is real work (server.decode_pool)."""
    obs = obj.get("obs") if isinstance(obj, dict) else None
    return isinstance(obs, dict) and any(jpeg.is_jpeg(v) for v in obs.values())


def submit(
    registry: Registry,
    name: str | None,
    obj: Any,
    transport: str,
    deadline: float,
    extra_fields: tuple[str, ...] = (),
) -> tuple[ModelEntry, Job, Future]:
    """Validate against the model served now and queue; if a reload swapped it out meanwhile, redo on the new one."""
    for _ in range(5):
        entry = registry.get(name)
        job = build_job(obj, entry, transport, deadline, extra_fields=extra_fields)
        fut = registry.submit(entry, job)
        if fut is not None:
            return entry, job, fut
    raise ApiError("not_ready", "the model set is being reloaded; try again", retry_after_s=1)


async def submit_from_loop(
    registry: Registry, name: str | None, obj: Any, transport: str, deadline: float
) -> tuple[ModelEntry, Job, Future]:
    """:func:`submit` for the event loop's transports (HTTP, WebSocket): a request with JPEG frames is validated on
    the decode pool (``registry.decoder``), any other here."""
    if carries_jpeg(obj):
        return await asyncio.wrap_future(registry.decoder.run(submit, registry, name, obj, transport, deadline))
    return submit(registry, name, obj, transport, deadline)


def model_info(entry: ModelEntry, s: Settings) -> dict:
    """A served model's info map on every transport (``GET /v1/models/{name}``, the WebSocket's first message,
    Zenoh's info key): the bundle's public metadata and the largest request body this server takes."""
    return {**entry.bundle.public_info(), "max_body_bytes": s.max_body_bytes}


def response(entry: ModelEntry, request_id: str, obs_timestamp: float | None, res: Result, t_received: float) -> dict:
    """The predict response map. It takes the job's fields, not the job: a done-callback that held the job would
    make a cycle (job -> future -> callback -> job) that keeps a retired model alive until a full GC."""
    out = {
        "actions": res.actions,
        "n_action_steps": entry.bundle.n_action_steps,
        "model": entry.bundle.name,
        "version": entry.bundle.version,
        "request_id": request_id,
    }
    if obs_timestamp is not None:
        out["obs_timestamp"] = obs_timestamp
    if res.prefix_len is not None:
        out["prefix_len"] = res.prefix_len
    out["timing"] = {
        "queue_ms": res.queue_s * 1000.0,
        "inference_ms": res.inference_s * 1000.0,
        "server_ms": (time.perf_counter() - t_received) * 1000.0,
    }
    return out


async def wait(fut: Future) -> Result:
    """Await a batcher future from the event loop (cancelling it if the caller goes away)."""
    return await asyncio.wrap_future(fut)
