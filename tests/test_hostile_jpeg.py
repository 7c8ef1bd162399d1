"""Hostile JPEG frames cost neither memory nor time (issue 37): the header parse follows the standard, decoding
runs off the event loop and off Zenoh's threads in a bounded pool, and a client that leaves mid-body is a 499."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import zenoh
from websockets.sync.client import connect

from client import jpeg, protocol, wire
from devkit.hostile_jpeg import fill_byte_jpeg
from devkit.server_harness import ServerThread, query_once_declared, zenoh_config
from devkit.servers import request_obs
from server.bundle import read_bundle
from server.config import Settings
from server.launch import LocalServer


def real_jpeg(h: int = 8, w: int = 8) -> bytes:
    return jpeg.encode(np.full((1, h, w, 3), 90, np.uint8), 90)["jpeg"][0]


def with_sof(marker: int, h: int, w: int) -> bytes:
    f = bytearray(real_jpeg())
    i = next(i for i in range(2, len(f) - 1) if f[i] == 0xFF and f[i + 1] == 0xC0)
    f[i + 1] = marker
    f[i + 5 : i + 9] = h.to_bytes(2, "big") + w.to_bytes(2, "big")
    return bytes(f)


def test_the_header_parse_skips_fill_bytes_and_sees_the_size_the_decoder_uses():
    for h, w in ((16384, 16384), (30000, 30000)):
        crafted = fill_byte_jpeg(h, w)
        assert jpeg.frame_size(crafted) == (h, w)  # not the decoy's 64 x 64
    plain = real_jpeg()
    assert jpeg.frame_size(plain[:2] + b"\xff\xff\xff" + plain[2:]) == (8, 8)  # a run of fill bytes
    assert jpeg.frame_size(plain[:2] + b"\xff\xd0\xff\x01" + plain[2:]) == (8, 8)  # RST0 and TEM: no length
    for marker in (0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
        assert jpeg.frame_size(with_sof(marker, 123, 45)) == (123, 45), hex(marker)


def test_a_frame_whose_size_cannot_be_read_before_decoding_is_refused():
    plain = real_jpeg()
    sof = plain.index(b"\xff\xc0")
    sos = plain.index(b"\xff\xda")
    assert jpeg.frame_size(plain[:2] + plain[sos:]) is None  # a scan before any frame header
    assert jpeg.frame_size(with_sof(0xC0, 0, 8)) is None  # height left to a DNL segment
    assert jpeg.frame_size(plain[: sof + 6]) is None  # the header runs past the data
    assert jpeg.frame_size(plain[:2] + b"\xff\xd9") is None  # the end before a frame
    with pytest.raises(ValueError, match="frame 0 is not a JPEG file"):
        jpeg.decode({"jpeg": [plain[:2] + plain[sos:]]}, (1, 8, 8, 3))


def peak_rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM"))) / 1024


@pytest.fixture
def served(models_dir, tmp_path):
    with LocalServer(models_dir, tmp_path, zenoh=True) as srv:
        yield srv


def test_the_fill_byte_frames_get_a_422_on_every_transport_without_reaching_the_decoder(served, models_dir):
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    key = next(k for k, s in bundle.obs_spec.items() if s["image"])
    obs = request_obs(bundle)
    httpx.post(served.url + "/v1/predict", content=wire.packb({"obs": obs}), headers={"content-type": protocol.MSGPACK})
    before = peak_rss_mb(served.proc.pid)
    cfg = zenoh_config(Path(served.workdir) / "client.json5", connect=[served.zenoh_endpoint])
    with zenoh.open(zenoh.Config.from_file(str(cfg))) as z, connect(served.url.replace("http", "ws") + "/") as ws:
        json.loads(wire.unpackb(ws.recv()) and "{}")  # the WebSocket's metadata message
        for h, w in ((16384, 16384), (30000, 30000)):
            body = wire.packb({"obs": {**obs, key: {"jpeg": [fill_byte_jpeg(h, w)] * bundle.n_obs_steps}}})
            r = httpx.post(served.url + "/v1/predict", content=body, headers={"content-type": protocol.MSGPACK})
            assert r.status_code == 422 and f"is {h}x{w}" in wire.unpackb(r.content)["error"]["message"]
            ws.send(body)
            err = json.loads(ws.recv())["error"]
            assert err["detail"]["status"] == 422 and f"is {h}x{w}" in err["message"]
            kind, reply = query_once_declared(
                z, protocol.zenoh_predict_key(protocol.DEFAULT_ZENOH_PREFIX, bundle.name), body
            )
            assert kind == "err" and f"is {h}x{w}" in reply["error"]["message"]
    assert peak_rss_mb(served.proc.pid) - before < 50


def slow_decode(monkeypatch, seconds: float) -> None:
    real = jpeg.decode

    def slow(value, shape):
        time.sleep(seconds)
        return real(value, shape)

    monkeypatch.setattr(jpeg, "decode", slow)


def test_a_slow_decode_holds_neither_healthz_nor_another_robots_request(models_dir, monkeypatch):
    slow_decode(monkeypatch, 3.0)
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    key = next(k for k, s in bundle.obs_spec.items() if s["image"])
    obs = request_obs(bundle)
    heavy = wire.packb({"obs": {**obs, key: jpeg.encode(obs[key], 90)}})
    raw = wire.packb({"obs": obs})
    settings = Settings(models_dir=models_dir, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning")
    with ServerThread(settings) as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        c.post("/v1/predict", content=raw, headers={"content-type": protocol.MSGPACK})  # warm
        done = {}

        def send_heavy():
            r = httpx.post(
                srv.url + "/v1/predict", content=heavy, headers={"content-type": protocol.MSGPACK}, timeout=30
            )
            done["heavy"] = (r.status_code, time.monotonic())

        t = threading.Thread(target=send_heavy)
        t.start()
        time.sleep(0.5)  # the heavy request is decoding
        assert c.get("/healthz").status_code == 200
        r = c.post("/v1/predict", content=raw, headers={"content-type": protocol.MSGPACK})
        answered = time.monotonic()
        assert r.status_code == 200 and "heavy" not in done
        t.join(30)
        assert done["heavy"][0] == 200 and done["heavy"][1] > answered


def test_a_flood_of_frames_gets_503_with_retry_after(models_dir, monkeypatch):
    slow_decode(monkeypatch, 1.0)
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    key = next(k for k, s in bundle.obs_spec.items() if s["image"])
    obs = request_obs(bundle)
    heavy = wire.packb({"obs": {**obs, key: jpeg.encode(obs[key], 90)}})
    settings = Settings(
        models_dir=models_dir, decode_workers=1, decode_queue=2, ort_intra_threads=1, log_level="warning"
    )
    with ServerThread(settings) as srv:
        replies = []

        def send():
            r = httpx.post(
                srv.url + "/v1/predict", content=heavy, headers={"content-type": protocol.MSGPACK}, timeout=30
            )
            replies.append((r.status_code, r.headers.get("retry-after")))

        threads = [threading.Thread(target=send) for _ in range(5)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
    assert sorted(s for s, _ in replies) == [200, 200, 503, 503, 503]
    assert all(ra == "1" for s, ra in replies if s == 503)


def test_a_client_gone_mid_body_is_a_499_not_a_500(models_dir, caplog):
    settings = Settings(models_dir=models_dir, ort_intra_threads=1, log_level="info")
    with ServerThread(settings) as srv:
        for _ in range(3):
            with socket.create_connection(("127.0.0.1", srv.port)) as s:
                s.sendall(
                    b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: application/msgpack\r\n"
                    b"Content-Length: 1000\r\n\r\n" + b"\x81" * 10
                )
            time.sleep(0.2)
        text = httpx.get(srv.url + "/metrics").text
    assert 'transport="http"' in text and 'status="499"' in text and 'status="500"' not in text, text
    assert not [r for r in caplog.records if r.levelname == "ERROR"]
