"""PolicyClient against a scripted stdlib http.server on 127.0.0.1.

This is the place for server behaviour that is hard to provoke on the real server (500, 503 with
Retry-After, a server that hangs or drops the connection after reading the request); every arrival is
counted, so "never resent" is checked by counting requests that reached the server. The real server's
error codes are exercised in tests/test_e2e_http.py.
"""

from __future__ import annotations

import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from client import PolicyClient, PolicyError, PolicyRejected, PolicyServerError, PolicyTimeout, PolicyUnavailable, wire
from client.protocol import ModelInfo, ObsSpec

OBS = {"agent_pos": np.zeros((2, 2), np.float32)}


class Script:
    """What the test server answers: a list of actions popped per predict arrival (the last one repeats)."""

    def __init__(self):
        self.steps: list = ["ok"]
        self.arrivals: list[dict] = []
        self.headers: list[dict] = []
        self.connections = 0
        self.lock = threading.Lock()

    def next(self):
        with self.lock:
            return self.steps.pop(0) if len(self.steps) > 1 else self.steps[0]


def make_handler(script: Script):
    class H(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def setup(self):
            super().setup()
            with script.lock:
                script.connections += 1

        def log_message(self, *a):
            pass

        def _send(self, status, body: dict, extra=None, ctype="application/msgpack"):
            data = wire.packb(body) if ctype == "application/msgpack" else body
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(data)))
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self):
            if self.path == "/healthz":
                self._send(200, {"status": "ok"})
            elif self.path == "/readyz":
                self._send(503, {"error": {"code": "not_ready", "message": "loading"}})
            else:
                self._send(200, {"models": [{"name": "m"}]})

        def do_POST(self):
            n = int(self.headers["Content-Length"])
            req = wire.unpackb(self.rfile.read(n))
            with script.lock:
                script.arrivals.append(req)
                script.headers.append(dict(self.headers))
            step = script.next()
            kind, *arg = step if isinstance(step, tuple) else (step,)
            if kind == "ok":
                rid = req["request_id"] if not arg else arg[0]
                self._send(
                    200,
                    {
                        "actions": np.ones((8, 2), np.float32),
                        "n_action_steps": 4,
                        "model": "m",
                        "version": "1",
                        "request_id": rid,
                        "timing": {"queue_ms": 1.0, "inference_ms": 2.0, "server_ms": 3.5},
                    },
                )
            elif kind == "error":
                status, code = arg[:2]
                extra = arg[2] if len(arg) > 2 else None
                self._send(status, {"error": {"code": code, "message": f"{code} happened", "detail": {"k": 1}}}, extra)
            elif kind == "text":
                self._send(arg[0], b"<html>bad gateway</html>", ctype="text/html")
            elif kind == "hang":
                time.sleep(arg[0])
            elif kind == "drop":
                self.close_connection = True
                self.connection.shutdown(socket.SHUT_RDWR)
            elif kind == "close_after":  # answer, then close the kept-alive connection
                self._send(
                    200,
                    {"actions": np.ones((8, 2), np.float32), "request_id": req["request_id"]},
                    {"Connection": "close"} if arg and arg[0] == "header" else None,
                )
                self.close_connection = True

    return H


@pytest.fixture
def server():
    script = Script()
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), make_handler(script))
    httpd.daemon_threads = True
    th = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    th.start()
    script.url = f"http://127.0.0.1:{httpd.server_address[1]}"
    yield script
    httpd.shutdown()
    httpd.server_close()


def test_predict_sends_the_design_request_and_fills_timings(server):
    c = PolicyClient(server.url, model="m", api_key="k3y", timeout_s=2)
    a = c.predict(OBS, seed=7, num_inference_steps=5, obs_timestamp=12.5)
    a2 = c.predict(OBS)
    assert a.shape == (8, 2) and a.dtype == np.float32 and np.array_equal(a, a2)
    req = server.arrivals[0]
    assert req["seed"] == 7 and req["num_inference_steps"] == 5 and req["obs_timestamp"] == 12.5
    assert np.array_equal(req["obs"]["agent_pos"], OBS["agent_pos"]) and len(req["request_id"]) == 32
    assert "seed" not in server.arrivals[1]
    assert server.headers[0]["Authorization"] == "Bearer k3y"
    assert server.headers[0]["Content-Type"] == "application/msgpack"
    assert server.connections == 1  # kept alive
    t = c.last_timing
    assert t.server_ms == 3.5 and t.inference_ms == 2.0 and t.round_trip_ms > 0
    assert t.network_ms == pytest.approx(max(t.round_trip_ms - 3.5, 0))
    s = c.stats.summary()
    assert s["round_trip_ms"]["n"] == 2 and s["server_ms"]["p50"] == 3.5
    assert "round_trip" in c.stats.table() and "server" in c.stats.table()
    c.close()


@pytest.mark.parametrize(
    "status,code,cls",
    [
        (400, "bad_request", PolicyRejected),
        (401, "unauthorized", PolicyRejected),
        (404, "unknown_model", PolicyRejected),
        (413, "too_large", PolicyRejected),
        (415, "unsupported_media_type", PolicyRejected),
        (422, "invalid_obs", PolicyRejected),
        (500, "internal", PolicyServerError),
        (503, "not_ready", PolicyUnavailable),
        (504, "deadline_exceeded", PolicyTimeout),
    ],
)
def test_error_codes_become_typed_errors_and_are_not_resent(server, status, code, cls):
    server.steps = [("error", status, code)]
    c = PolicyClient(server.url, timeout_s=2)
    with pytest.raises(cls) as ei:
        c.predict(OBS)
    e = ei.value
    assert e.status == status and e.code == code and e.message == f"{code} happened" and e.detail == {"k": 1}
    assert isinstance(e, PolicyError)
    assert len(server.arrivals) == 1


def test_503_with_retry_after_is_retried_then_succeeds(server):
    server.steps = [("error", 503, "queue_full", {"Retry-After": "0"})] * 2 + ["ok"]
    c = PolicyClient(server.url, timeout_s=2, max_retries=3)
    assert c.predict(OBS).shape == (8, 2)
    assert len(server.arrivals) == 3


def test_503_with_retry_after_is_bounded(server):
    server.steps = [("error", 503, "queue_full", {"Retry-After": "0"})]
    c = PolicyClient(server.url, timeout_s=2, max_retries=2)
    with pytest.raises(PolicyUnavailable) as ei:
        c.predict(OBS)
    assert ei.value.code == "queue_full" and ei.value.retry_after_s == 0
    assert len(server.arrivals) == 3  # 1 + max_retries


def test_read_timeout_after_sending_is_not_resent(server):
    server.steps = [("hang", 1.0), "ok"]
    c = PolicyClient(server.url, timeout_s=0.3, max_retries=3)
    with pytest.raises(PolicyTimeout):
        c.predict(OBS)
    time.sleep(0.2)
    assert len(server.arrivals) == 1
    assert c.predict(OBS).shape == (8, 2)  # a fresh connection afterwards
    assert len(server.arrivals) == 2


def test_connection_dropped_after_the_request_arrived_is_not_resent(server):
    server.steps = [("drop",), "ok"]
    c = PolicyClient(server.url, timeout_s=2, max_retries=3)
    with pytest.raises(PolicyUnavailable) as ei:
        c.predict(OBS)
    assert "not resent" in str(ei.value)
    assert len(server.arrivals) == 1
    c.predict(OBS)  # reconnects
    assert len(server.arrivals) == 2


@pytest.mark.parametrize("lost", [("drop",), ("text", 500), ("text", 502), ("error", 503, "shutting_down")])
def test_failover_resends_a_lost_answer_with_the_same_request_and_seed(server, lost):
    """A connection dropped after sending, a proxy's bare 5xx (Ray Serve's when its replica died) or a 503 the
    server did not compute: resent once, unseen by the caller, with the same request id and a seed drawn for it."""
    server.steps = [lost, "ok"]
    c = PolicyClient(server.url, timeout_s=2, max_retries=0, failover=True)
    assert c.predict(OBS).shape == (8, 2)
    assert c.resent == 1 and len(server.arrivals) == 2
    first, second = server.arrivals
    assert isinstance(first["seed"], int) and first["seed"] == second["seed"]
    assert first["request_id"] == second["request_id"]
    server.steps = ["ok"]
    c.predict(OBS, seed=4)
    assert server.arrivals[-1]["seed"] == 4  # the caller's seed is kept


@pytest.mark.parametrize("answer", [("error", 422, "invalid_request"), ("error", 500, "inference_failed")])
def test_failover_does_not_resend_what_every_replica_would_answer_alike(server, answer):
    server.steps = [answer, "ok"]
    c = PolicyClient(server.url, timeout_s=2, max_retries=0, failover=True)
    with pytest.raises(PolicyError):
        c.predict(OBS)
    assert c.resent == 0 and len(server.arrivals) == 1


def test_failover_stops_at_the_deadline(server):
    server.steps = [("drop",)]
    c = PolicyClient(server.url, timeout_s=0.5, max_retries=0, failover=True)
    t0 = time.monotonic()
    with pytest.raises(PolicyUnavailable):
        c.predict(OBS)
    assert time.monotonic() - t0 < 1.5 and c.resent >= 1


@pytest.mark.parametrize("how", ["header", "silent"])
def test_kept_alive_connection_closed_by_the_server_is_reopened_before_sending(server, how):
    server.steps = [("close_after", how), "ok"]
    c = PolicyClient(server.url, timeout_s=2, max_retries=0)  # no retries: the reopen is not a resend
    c.predict(OBS)
    time.sleep(0.05)  # the server's FIN arrives
    c.predict(OBS)
    assert len(server.arrivals) == 2 and server.connections == 2


def test_connection_refused_is_retried_a_bounded_number_of_times():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens on port now
    c = PolicyClient(f"http://127.0.0.1:{port}", timeout_s=2, max_retries=2, backoff_s=(0.01, 0.02))
    with pytest.raises(PolicyUnavailable) as ei:
        c.predict(OBS)
    assert ei.value.code == "unreachable" and c.attempts == 3


def test_non_design_error_body_and_wrong_request_id(server):
    server.steps = [("text", 502), ("ok", "someone-else")]
    c = PolicyClient(server.url, timeout_s=2)
    with pytest.raises(PolicyServerError) as ei:
        c.predict(OBS)
    assert ei.value.status == 502
    with pytest.raises(PolicyServerError, match="reply is for request"):
        c.predict(OBS)


def test_info_and_health(server):
    c = PolicyClient(server.url, timeout_s=2)
    assert c.info() == {"models": [{"name": "m"}]}
    h = c.health()
    assert h["live"] is True and h["ready"] is False and h["readyz"]["error"]["code"] == "not_ready"


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="url"):
        PolicyClient("127.0.0.1:8000")
    with pytest.raises(ValueError, match="timeout_s"):
        PolicyClient("http://127.0.0.1:1", timeout_s=0)
    c = PolicyClient("http://127.0.0.1:1")
    with pytest.raises(TypeError, match="obs"):
        c.predict([1, 2])
    with pytest.raises(ValueError, match="seed"):
        c.predict(OBS, seed=-1)
    with pytest.raises(ValueError, match="num_inference_steps"):
        c.predict(OBS, num_inference_steps=0)


def test_model_info_reads_one_model_or_the_listing_and_names_what_is_missing():
    one = {
        "name": "peg",
        "version": "2",
        "obs_spec": {
            "img": {"shape": [8, 8, 3], "dtype": "uint8", "image": True},
            "pos": {"shape": [3], "dtype": "float32"},
        },
        "n_obs_steps": 2,
        "n_action_steps": 8,
        "horizon": 16,
        "action_dim": 3,
    }
    m = ModelInfo.from_info(one)
    assert m.name == "peg" and m.version == "2" and (m.horizon, m.n_obs_steps, m.n_action_steps) == (16, 2, 8)
    assert m.obs_spec == {"img": ObsSpec((8, 8, 3), "uint8", True), "pos": ObsSpec((3,), "float32", False)}
    other = {**one, "name": "cup"}
    listing = {"default_model": "cup", "models": [one, other]}
    assert ModelInfo.from_info(listing).name == "cup"  # the default
    assert ModelInfo.from_info(listing, "peg").name == "peg"
    with pytest.raises(ValueError, match="does not serve model 'x'.*'cup', 'peg'"):
        ModelInfo.from_info(listing, "x")
    with pytest.raises(ValueError, match="serves no model"):
        ModelInfo.from_info({"models": []})
    with pytest.raises(ValueError, match="lacks 'horizon'"):
        ModelInfo.from_info({k: v for k, v in one.items() if k != "horizon"})
