"""The one msgpack codec shared by client and server (DESIGN.md §4).

Byte for byte what openpi-client's ``msgpack_numpy.packb`` writes:

* a numpy array is the map ``{b"__ndarray__": True, b"data": <raw C-order bytes>,
  b"dtype": dtype.str, b"shape": [...]}``;
* a numpy scalar is ``{b"__npgeneric__": True, b"data": <python value>, b"dtype": dtype.str}``
  (``np.float64`` is a subclass of ``float`` and is written as a plain msgpack float, as
  openpi's packer does).

Decoding is strict because the server decodes untrusted bytes: the input size, the number of
arrays and every array's byte size are capped; only the dtypes of ``ALLOWED_DTYPES`` pass;
an array's byte length must equal ``prod(shape) * itemsize``; msgpack ext types (the
timestamp type included) are refused.  Decoders accept the marker keys as ``bytes`` (what
openpi writes) or as ``str``.  Every refusal is a :class:`WireError` naming what was wrong.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

__all__ = [
    "ALLOWED_DTYPES",
    "DEFAULT_MAX_ARRAYS",
    "DEFAULT_MAX_ARRAY_BYTES",
    "DEFAULT_MAX_BYTES",
    "WireError",
    "packb",
    "unpackb",
]

#: numpy dtype names that may cross the wire (either byte order for multi-byte types)
ALLOWED_DTYPES = ("bool", "uint8", "int32", "int64", "float16", "float32", "float64")
_ALLOWED = frozenset(np.dtype(n) for n in ALLOWED_DTYPES)

DEFAULT_MAX_BYTES = 8 * 1024 * 1024
DEFAULT_MAX_ARRAYS = 64
DEFAULT_MAX_ARRAY_BYTES = 8 * 1024 * 1024
#: entries of any one map: a request has a handful of fields and at most DEFAULT_MAX_ARRAYS observation keys;
#: msgpack refuses a longer map as it reads its header, before building it
MAX_MAP_LEN = 1024
_MAX_NDIM = 32

_ND_KEYS = {"__ndarray__", "data", "dtype", "shape"}
_NG_KEYS = {"__npgeneric__", "data", "dtype"}


class WireError(ValueError):
    """Bytes that are not a valid message of this wire format, or an object it cannot carry."""


def _allowed_dtype(dt: np.dtype) -> bool:
    return dt.newbyteorder("=") in _ALLOWED


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)):
        if not _allowed_dtype(obj.dtype):
            raise WireError(
                f"cannot pack numpy dtype {obj.dtype} ({obj.dtype.str!r}); allowed: {', '.join(ALLOWED_DTYPES)}"
            )
        if isinstance(obj, np.ndarray):
            return {
                b"__ndarray__": True,
                b"data": obj.tobytes(),
                b"dtype": obj.dtype.str,
                b"shape": obj.shape,
            }
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireError(f"cannot pack object of type {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """Serialise ``obj`` (dicts, lists, str, bytes, numbers, None, numpy arrays/scalars)."""
    try:
        return msgpack.packb(obj, default=_pack_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot pack: {e}") from e


def _norm_key(k: Any) -> Any:
    if isinstance(k, bytes):
        try:
            return k.decode("ascii")
        except UnicodeDecodeError:
            return k
    return k


def _parse_dtype(raw: Any, what: str) -> np.dtype:
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("ascii")
        except UnicodeDecodeError:
            raise WireError(f"{what}: dtype is not ASCII") from None
    if not isinstance(raw, str):
        raise WireError(f"{what}: dtype must be a string like '<f4', got {type(raw).__name__}")
    if len(raw) > 8:
        raise WireError(f"{what}: dtype {raw[:16]!r} is not one of {', '.join(ALLOWED_DTYPES)}")
    try:
        dt = np.dtype(raw)
    except (TypeError, ValueError):
        raise WireError(f"{what}: unknown dtype {raw!r}") from None
    if not _allowed_dtype(dt):
        raise WireError(f"{what}: dtype {raw!r} ({dt}) is not allowed; allowed: {', '.join(ALLOWED_DTYPES)}")
    return dt


class _Decoder:
    def __init__(self, max_arrays: int, max_array_bytes: int):
        self.max_arrays = max_arrays
        self.max_array_bytes = max_array_bytes
        self.n_arrays = 0

    def _count(self) -> None:
        self.n_arrays += 1
        if self.n_arrays > self.max_arrays:
            raise WireError(f"too many arrays in message: more than {self.max_arrays}")

    def list_hook(self, items: list) -> list:
        for v in items:
            if isinstance(v, msgpack.Timestamp):
                raise WireError("msgpack ext types (timestamp) are not allowed")
        return items

    def object_hook(self, obj: dict) -> Any:
        for v in obj.values():
            if isinstance(v, msgpack.Timestamp):
                raise WireError("msgpack ext types (timestamp) are not allowed")
        if b"__ndarray__" in obj or "__ndarray__" in obj:
            return self._ndarray(obj, {_norm_key(k): k for k in obj})
        if b"__npgeneric__" in obj or "__npgeneric__" in obj:
            return self._npgeneric(obj, {_norm_key(k): k for k in obj})
        return obj

    def _ndarray(self, obj: dict, keys: dict) -> np.ndarray:
        self._count()
        if set(keys) != _ND_KEYS:
            missing = sorted(_ND_KEYS - set(keys))
            extra = sorted(map(str, set(keys) - _ND_KEYS))
            raise WireError(f"ndarray map: missing keys {missing}, unexpected keys {extra}")
        if obj[keys["__ndarray__"]] is not True:
            raise WireError("ndarray map: __ndarray__ must be true")
        dt = _parse_dtype(obj[keys["dtype"]], "ndarray")
        shape = obj[keys["shape"]]
        if not isinstance(shape, list) or len(shape) > _MAX_NDIM:
            raise WireError(f"ndarray: shape must be a list of at most {_MAX_NDIM} integers, got {shape!r:.80}")
        n = 1
        for s in shape:
            if type(s) is not int or s < 0:
                raise WireError(f"ndarray: shape must contain non-negative integers, got {shape!r:.80}")
            n *= s
        data = obj[keys["data"]]
        if not isinstance(data, bytes):
            raise WireError(f"ndarray: data must be binary, got {type(data).__name__}")
        want = n * dt.itemsize
        if want > self.max_array_bytes or len(data) > self.max_array_bytes:
            raise WireError(
                f"ndarray: {max(want, len(data))} bytes exceeds the per-array limit of {self.max_array_bytes} bytes"
            )
        if len(data) != want:
            raise WireError(f"ndarray: data is {len(data)} bytes but shape {shape} of dtype {dt} needs {want} bytes")
        arr = np.frombuffer(data, dtype=dt).reshape(shape)
        native = dt.newbyteorder("=")
        return arr.astype(native) if dt != native else arr.copy()

    def _npgeneric(self, obj: dict, keys: dict) -> np.generic:
        self._count()
        if set(keys) != _NG_KEYS:
            missing = sorted(_NG_KEYS - set(keys))
            extra = sorted(map(str, set(keys) - _NG_KEYS))
            raise WireError(f"npgeneric map: missing keys {missing}, unexpected keys {extra}")
        if obj[keys["__npgeneric__"]] is not True:
            raise WireError("npgeneric map: __npgeneric__ must be true")
        dt = _parse_dtype(obj[keys["dtype"]], "npgeneric")
        value = obj[keys["data"]]
        if dt.kind == "b":
            ok = type(value) is bool
        elif dt.kind in "iu":
            ok = type(value) is int
        else:
            ok = type(value) in (int, float)
        if not ok:
            raise WireError(f"npgeneric: value {value!r:.40} of type {type(value).__name__} does not fit dtype {dt}")
        if dt.kind in "iu" and not np.iinfo(dt).min <= value <= np.iinfo(dt).max:  # NumPy < 2 would wrap it around
            raise WireError(f"npgeneric: value {value!r:.40} does not fit dtype {dt}")
        try:
            return dt.newbyteorder("=").type(value)
        except (OverflowError, ValueError) as e:
            raise WireError(f"npgeneric: value {value!r:.40} does not fit dtype {dt}: {e}") from None


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack ext types are not allowed (got ext type {code})")


def unpackb(
    data: bytes,
    *,
    max_bytes: int = DEFAULT_MAX_BYTES,
    max_arrays: int = DEFAULT_MAX_ARRAYS,
    max_array_bytes: int = DEFAULT_MAX_ARRAY_BYTES,
) -> Any:
    """Decode one message; raise :class:`WireError` for anything not valid or over a limit.

    Arrays come back as writable, native-byte-order numpy arrays; marker keys may be bytes or str.
    """
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    if not isinstance(data, bytes):
        raise WireError(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise WireError(f"message is {len(data)} bytes, over the limit of {max_bytes} bytes")
    if not data:
        raise WireError("empty message")
    dec = _Decoder(max_arrays, max_array_bytes)
    try:
        out = msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            object_hook=dec.object_hook,
            list_hook=dec.list_hook,
            ext_hook=_refuse_ext,
            max_map_len=MAX_MAP_LEN,
        )
    except WireError:
        raise
    except msgpack.ExtraData:
        raise WireError("trailing bytes after the msgpack message") from None
    except msgpack.StackError:
        raise WireError("msgpack message nested too deeply") from None
    except UnicodeDecodeError:
        raise WireError("msgpack string is not valid UTF-8") from None
    except (ValueError, TypeError, msgpack.FormatError, msgpack.UnpackException) as e:
        raise WireError(f"not a valid msgpack message: {e or type(e).__name__}") from None
    if isinstance(out, msgpack.Timestamp):
        raise WireError("msgpack ext types (timestamp) are not allowed")
    return out
