"""JPEG observations (client.jpeg, DESIGN.md §4): the format, the server's decoding before the graph, and its
refusals, each a 422 naming the key, checked from the frame headers before anything is decoded."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from client import PolicyClient, PolicyRejected, jpeg, wire
from devkit.server_harness import ServerThread
from devkit.servers import request_obs
from server.bundle import read_bundle
from server.config import Settings


def frames(n: int = 2, size: int = 32, seed: int = 0) -> np.ndarray:
    """Smooth RGB frames (a gradient and a disc), what a camera sees more than noise does."""
    y, x = np.mgrid[:size, :size] / size
    out = np.empty((n, size, size, 3), np.uint8)
    for i in range(n):
        disc = ((x - 0.3 - 0.1 * i - 0.05 * seed) ** 2 + (y - 0.5) ** 2) < 0.05
        out[i, ..., 0], out[i, ..., 1], out[i, ..., 2] = 255 * x, 255 * y, 220 * disc
    return out


def test_frames_round_trip_within_the_codec_error_and_headers_give_the_size():
    raw = frames()
    enc = jpeg.encode(raw, 90)
    assert jpeg.is_jpeg(enc) and len(enc["jpeg"]) == 2 and all(isinstance(f, bytes) for f in enc["jpeg"])
    assert sum(map(len, enc["jpeg"])) < raw.nbytes / 3
    assert jpeg.frame_size(enc["jpeg"][0]) == (32, 32)
    back = jpeg.decode(enc, raw.shape)
    assert back.dtype == np.uint8 and np.abs(back.astype(int) - raw).mean() < 8  # 4:2:0 chroma on 32 px
    low = jpeg.decode(jpeg.encode(raw, 10), raw.shape)
    assert np.abs(low.astype(int) - raw).mean() > np.abs(back.astype(int) - raw).mean()  # quality is the robot's
    obs = jpeg.compress({"cam": raw, "pos": np.zeros((2, 3), np.float32)}, quality=90)
    assert jpeg.is_jpeg(obs["cam"]) and isinstance(obs["pos"], np.ndarray)
    with pytest.raises(KeyError, match="wrist"):
        jpeg.compress({"cam": raw}, quality={"wrist": 90})


def test_refusals_name_what_is_wrong_before_decoding():
    raw = frames()
    good = jpeg.encode(raw, 90)
    with pytest.raises(ValueError, match="expected 3 JPEG frames"):
        jpeg.decode(good, (3, 32, 32, 3))
    with pytest.raises(ValueError, match="frame 0 is 32x32, the model takes 64x64"):
        jpeg.decode(good, (2, 64, 64, 3))
    with pytest.raises(ValueError, match="frame 1 is not a JPEG"):
        jpeg.decode({"jpeg": [good["jpeg"][0], b"\x89PNG not a jpeg"]}, raw.shape)
    with pytest.raises(ValueError, match="list of JPEG files"):
        jpeg.decode({"jpeg": "abc"}, raw.shape)
    # a 300-byte file whose header declares a 60000 x 60000 image: refused from the header, never decoded
    f = bytearray(good["jpeg"][0])
    sof = next(i for i in range(2, len(f) - 1) if f[i] == 0xFF and f[i + 1] in (0xC0, 0xC2))
    f[sof + 5 : sof + 9] = (60000).to_bytes(2, "big") * 2
    with pytest.raises(ValueError, match="60000x60000"):
        jpeg.decode({"jpeg": [bytes(f[:300]), good["jpeg"][1]]}, raw.shape)


def test_the_server_decodes_jpeg_before_the_graph_and_refuses_a_mismatch_with_a_422(models_dir):
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    image_key = next(k for k, s in bundle.obs_spec.items() if s["image"])
    shape = (bundle.n_obs_steps, *bundle.obs_spec[image_key]["shape"])
    obs = request_obs(bundle)
    obs[image_key] = frames(shape[0], shape[1])[..., : shape[3]]
    compressed = jpeg.compress(obs, quality=90)
    decoded = {**obs, image_key: jpeg.decode(compressed[image_key], shape)}
    settings = Settings(models_dir=models_dir, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning")
    with ServerThread(settings) as srv, PolicyClient(srv.url, timeout_s=30) as c:
        via_jpeg, via_raw = c.predict(compressed, seed=3), c.predict(decoded, seed=3)
        np.testing.assert_array_equal(via_jpeg, via_raw)  # the graph sees exactly the decoded frames
        bigger = {**obs, image_key: jpeg.encode(frames(shape[0], 2 * shape[1]), 90)}
        with pytest.raises(PolicyRejected) as e:
            c.predict(bigger)
        assert e.value.status == 422 and image_key in e.value.message and "the model takes" in e.value.message
        r = httpx.post(
            srv.url + "/v1/predict",
            content=wire.packb({"obs": {**obs, image_key: {"jpeg": [b"nope"] * shape[0]}}}),
            headers={"content-type": "application/msgpack"},
            timeout=30,
        )
        assert r.status_code == 422 and "not a JPEG" in wire.unpackb(r.content)["error"]["message"]
