"""client/wire.py: round trips, every refusal, and byte compatibility with openpi-client's msgpack_numpy."""

import msgpack
import numpy as np
import pytest

from client.wire import ALLOWED_DTYPES, WireError, packb, unpackb

# Bytes written by openpi-client's msgpack_numpy.packb (msgpack.packb(obj, default=pack_array), use_bin_type=True)
# for the objects below; written out literally so the test does not depend on openpi.
REFERENCE = {
    "f32": (
        np.array([1.0, 2.0], dtype=np.float32),
        "84c40b5f5f6e6461727261795f5fc3c40464617461c4080000803f00000040c4056474797065a33c6634c40573686170659102",
    ),
    "u8": (
        np.arange(6, dtype=np.uint8).reshape(2, 1, 3),
        "84c40b5f5f6e6461727261795f5fc3c40464617461c406000102030405c4056474797065a37c7531c405736861706593020103",
    ),
    "bool": (
        np.array([True, False]),
        "84c40b5f5f6e6461727261795f5fc3c40464617461c4020100c4056474797065a37c6231c40573686170659102",
    ),
    "i64_scalar": (
        np.int64(7),
        "83c40d5f5f6e7067656e657269635f5fc3c4046461746107c4056474797065a33c6938",
    ),
    "f32_scalar": (
        np.float32(0.25),
        "83c40d5f5f6e7067656e657269635f5fc3c40464617461cb3fd0000000000000c4056474797065a33c6634",
    ),
    "request": (
        {"obs": {"state": np.array([[0.5, -1.0]], dtype=np.float32)}, "seed": 3},
        "82a36f627381a5737461746584c40b5f5f6e6461727261795f5fc3c40464617461c4080000003f000080bf"
        "c4056474797065a33c6634c4057368617065920102a47365656403",
    ),
}


def _openpi_unpackb(data: bytes):
    """openpi-client msgpack_numpy.unpackb, as published (object_hook=unpack_array)."""

    def unpack_array(obj):
        if b"__ndarray__" in obj:
            return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
        if b"__npgeneric__" in obj:
            return np.dtype(obj[b"dtype"]).type(obj[b"data"])
        return obj

    return msgpack.unpackb(data, object_hook=unpack_array)


def _assert_same(a, b):
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (np.ndarray, np.generic)):
        assert type(a) is type(b) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b and type(a) is type(b)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_our_bytes_equal_openpi_bytes(name):
    obj, hexbytes = REFERENCE[name]
    assert packb(obj) == bytes.fromhex(hexbytes)


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_openpi_bytes_decode_with_ours(name):
    obj, hexbytes = REFERENCE[name]
    _assert_same(unpackb(bytes.fromhex(hexbytes)), obj)


def test_our_reply_decodes_with_openpi_unpacker():
    reply = {
        "actions": np.random.default_rng(0).standard_normal((16, 2)).astype(np.float32),
        "n_action_steps": 8,
        "model": "m",
        "version": "1",
        "request_id": "r",
        "timing": {"queue_ms": 0.1, "inference_ms": 2.0, "server_ms": 2.5},
    }
    back = _openpi_unpackb(packb(reply))
    np.testing.assert_array_equal(back["actions"], reply["actions"])
    assert back["actions"].dtype == np.float32
    assert back["timing"] == reply["timing"] and back["model"] == "m"


@pytest.mark.parametrize("dtype", ALLOWED_DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (3,), (2, 3, 4)])
def test_round_trip_every_dtype_and_shape(dtype, shape):
    rng = np.random.default_rng(1)
    a = np.asarray(rng.standard_normal(shape) * 10).astype(dtype)
    back = unpackb(packb({"a": a, "s": a.dtype.type(1)}))
    # np.float64 subclasses float: msgpack (and so openpi's packer) writes it as a plain float
    scalar = 1.0 if dtype == "float64" else a.dtype.type(1)
    _assert_same(back, {"a": a, "s": scalar})
    assert back["a"].flags.writeable


def test_round_trip_plain_values_and_non_contiguous():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)[:, ::2]
    obj = {"x": a, "l": [1, 2.5, "s", None, True, b"raw"], "n": {"deep": [a.T]}}
    back = unpackb(packb(obj))
    np.testing.assert_array_equal(back["x"], a)
    np.testing.assert_array_equal(back["n"]["deep"][0], a.T)
    assert back["l"] == [1, 2.5, "s", None, True, b"raw"]


def test_string_marker_keys_accepted():
    data = msgpack.packb(
        {"__ndarray__": True, "data": np.float32([3, 4]).tobytes(), "dtype": "<f4", "shape": [2]}, use_bin_type=True
    )
    np.testing.assert_array_equal(unpackb(data), np.float32([3, 4]))
    data = msgpack.packb({"__npgeneric__": True, "data": 5, "dtype": "<i4"}, use_bin_type=True)
    v = unpackb(data)
    assert v == 5 and v.dtype == np.int32


def test_big_endian_decodes_to_native():
    a = np.array([1.5, -2.0], dtype=">f4")
    back = unpackb(packb(a))
    assert back.dtype == np.dtype("<f4") or back.dtype.isnative
    np.testing.assert_array_equal(back, a)


def _nd(data: bytes, dtype, shape, **extra):
    m = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
    m.update(extra)
    return msgpack.packb(m, use_bin_type=True)


@pytest.mark.parametrize(
    "raw, needle",
    [
        (_nd(b"\0" * 8, "|O", [1]), "not allowed"),
        (_nd(b"\0" * 8, "<c8", [1]), "not allowed"),
        (_nd(b"\0" * 4, "|V4", [1]), "not allowed"),
        (_nd(b"\0" * 2, "<i2", [1]), "not allowed"),
        (_nd(b"\0" * 4, "<U1", [1]), "not allowed"),
        (_nd(b"\0" * 8, "notadtype", [1]), "dtype"),
        (_nd(b"\0" * 8, 7, [1]), "dtype must be a string"),
        (_nd(b"\0" * 7, "<f4", [2]), "needs 8 bytes"),
        (_nd(b"\0" * 9, "<f4", [2]), "needs 8 bytes"),
        (_nd(b"\0" * 8, "<f4", [-2]), "non-negative"),
        (_nd(b"\0" * 8, "<f4", [2.0]), "non-negative"),
        (_nd(b"\0" * 8, "<f4", "2"), "shape must be a list"),
        (_nd(b"\0" * 8, "<f4", [1] * 40), "shape must be a list"),
        (_nd("text", "<f4", [1]), "data must be binary"),
        (_nd(b"\0" * 4, "<f4", [1], extra=1), "unexpected keys"),
        (msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "<f4"}), "missing keys ['shape']"),
        (msgpack.packb({b"__ndarray__": 1, b"data": b"", b"dtype": "<f4", b"shape": [0]}), "must be true"),
        (msgpack.packb({b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}), "does not fit"),
        (msgpack.packb({b"__npgeneric__": True, b"data": 2**40, b"dtype": "<i4"}), "does not fit"),
        (msgpack.packb({b"__npgeneric__": True, b"data": 1.5, b"dtype": "<i8"}), "does not fit"),
        (msgpack.packb({b"__npgeneric__": True, b"data": 1, b"dtype": "|O"}), "not allowed"),
        (msgpack.packb(msgpack.ExtType(5, b"abc")), "ext type"),
        (msgpack.packb({"t": msgpack.Timestamp(1, 0)}), "timestamp"),
        (msgpack.packb([msgpack.Timestamp(1, 0)]), "timestamp"),
        (msgpack.packb(msgpack.Timestamp(1, 0)), "timestamp"),
        (b"\x81\x01\x02", "not a valid msgpack"),  # int map key
        (b"\x92\x01", "not a valid msgpack"),  # truncated
        (b"\xc1", "not a valid msgpack"),  # reserved byte
        (b"\x01\x02", "trailing bytes"),
        (b"\xa2\xff\xfe", "UTF-8"),
        (b"\x91" * 5000 + b"\xc0", "nested too deeply"),
        (b"", "empty"),
    ],
)
def test_refusals_name_the_problem(raw, needle):
    with pytest.raises(WireError) as ei:
        unpackb(raw)
    assert needle in str(ei.value)


def test_limits():
    a = np.zeros(100, dtype=np.float32)
    with pytest.raises(WireError, match="over the limit of 100 bytes"):
        unpackb(packb(a), max_bytes=100)
    with pytest.raises(WireError, match="per-array limit of 399 bytes"):
        unpackb(packb(a), max_array_bytes=399)
    assert unpackb(packb(a), max_array_bytes=400).shape == (100,)
    with pytest.raises(WireError, match="too many arrays"):
        unpackb(packb([a[:1]] * 3), max_arrays=2)
    assert len(unpackb(packb([a[:1]] * 2), max_arrays=2)) == 2
    # a shape claiming a huge array is refused by the cap before any size comparison allocates
    with pytest.raises(WireError, match="per-array limit"):
        unpackb(_nd(b"\0" * 4, "<f8", [2**31, 2**31]))
    with pytest.raises(WireError, match="expected bytes"):
        unpackb("not bytes")
    assert unpackb(bytearray(packb(1))) == 1


def test_pack_refusals():
    with pytest.raises(WireError, match="complex"):
        packb(np.zeros(2, dtype=np.complex64))
    with pytest.raises(WireError, match="object"):
        packb(np.array([None, 1], dtype=object))
    with pytest.raises(WireError, match="int16"):
        packb(np.int16(3))
    with pytest.raises(WireError, match="set"):
        packb({1, 2})


def test_wire_error_is_value_error():
    assert issubclass(WireError, ValueError)
