"""ZenohPolicyClient against a scripted Zenoh peer in the test (queryable / subscriber written here, so
error replies, hangs and arrivals can be controlled and counted); the real server over Zenoh is in
tests/test_e2e_zenoh.py. Peers only, multicast scouting off, explicit tcp/127.0.0.1:<port> endpoints."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from client import (  # noqa: E402
    PolicyRejected,
    PolicyTimeout,
    PolicyUnavailable,
    ZenohPolicyClient,
    wire,  # noqa: E402
)
from server.launch import free_port  # noqa: E402

OBS = {"agent_pos": np.zeros((2, 2), np.float32)}


def ok_reply(req):
    return {
        "actions": np.full((8, 2), 3.0, np.float32),
        "n_action_steps": 4,
        "model": "m",
        "version": "1",
        "request_id": req["request_id"],
        "timing": {"queue_ms": 0.5, "inference_ms": 1.5, "server_ms": 2.5},
    }


class FakeServer:
    """A Zenoh peer listening on 127.0.0.1:<port> with a queryable for model 'm' and a robot 'r1' stream."""

    def __init__(self):
        self.port = free_port()
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.port}"]))
        self.session = zenoh.open(cfg)
        self.arrivals: list[dict] = []
        self.mode = "ok"
        self.queryable = None
        self.subscriber = None

    def serve_queries(self):
        self.queryable = self.session.declare_queryable("dpag/models/m/predict", self._on_query)
        self.info_queryable = self.session.declare_queryable(
            "dpag/models/m/info", lambda q: q.reply("dpag/models/m/info", wire.packb({"name": "m", "horizon": 8}))
        )

    def _on_query(self, q):
        req = wire.unpackb(q.payload.to_bytes())
        self.arrivals.append(req)
        if self.mode == "ok":
            q.reply("dpag/models/m/predict", wire.packb(ok_reply(req)))
        elif self.mode == "hang":
            time.sleep(1.0)  # longer than the client's timeout: no answer in time
        else:
            status, code = self.mode
            q.reply_err(
                wire.packb(
                    {
                        "error": {
                            "code": code,
                            "message": f"{code}!",
                            "detail": {"status": status, "request_id": req["request_id"]},
                        }
                    }
                )
            )

    def serve_stream(self):
        pub_key = "dpag/robots/r1/actions"

        def on_obs(sample):
            req = wire.unpackb(sample.payload.to_bytes())
            self.arrivals.append(req)
            other = dict(ok_reply(req), request_id="someone-else", actions=np.zeros((8, 2), np.float32))
            self.session.put(pub_key, wire.packb(other))  # an unrelated message first
            if self.mode == "ok":
                self.session.put(pub_key, wire.packb(ok_reply(req)))
            elif self.mode != "hang":
                status, code = self.mode
                self.session.put(
                    pub_key,
                    wire.packb(
                        {
                            "error": {
                                "code": code,
                                "message": "no",
                                "detail": {"status": status, "request_id": req["request_id"]},
                            }
                        }
                    ),
                )

        self.subscriber = self.session.declare_subscriber("dpag/robots/*/obs", on_obs)

    def close(self):
        for e in (self.queryable, self.subscriber):
            if e is not None:
                e.undeclare()
        self.session.close()


@pytest.fixture
def fake():
    f = FakeServer()
    yield f
    f.close()


def client(fake, **kw):
    return ZenohPolicyClient(connect=[f"tcp/127.0.0.1:{fake.port}"], **kw)


def wait_matching(c, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not c.health()["ready"] and time.monotonic() < deadline:
        time.sleep(0.02)


def test_query_mode_predict_and_timings(fake):
    fake.serve_queries()
    with client(fake, model="m", timeout_s=3) as c:
        a = c.predict(OBS, seed=3)
        assert a.shape == (8, 2) and np.all(a == 3.0)
        assert fake.arrivals[0]["seed"] == 3 and np.array_equal(fake.arrivals[0]["obs"]["agent_pos"], OBS["agent_pos"])
        assert c.last_timing.server_ms == 2.5 and c.last_timing.round_trip_ms > 0
        assert c.stats.summary()["round_trip_ms"]["n"] == 1
        assert c.info() == {"name": "m", "horizon": 8}  # the info key's map, as GET /v1/models/{name}


@pytest.mark.parametrize(
    "status,code,cls",
    [
        (422, "invalid_request", PolicyRejected),
        (503, "queue_full", PolicyUnavailable),
        (504, "deadline_exceeded", PolicyTimeout),
    ],
)
def test_query_error_replies_are_typed_and_not_resent(fake, status, code, cls):
    fake.serve_queries()
    fake.mode = (status, code)
    with client(fake, model="m", timeout_s=3) as c:
        with pytest.raises(cls) as ei:
            c.predict(OBS)
        assert ei.value.status == status and ei.value.code == code and ei.value.message == f"{code}!"
    assert len(fake.arrivals) == 1


def test_query_timeout_is_not_resent(fake):
    fake.serve_queries()
    fake.mode = "hang"
    with client(fake, model="m", timeout_s=0.3) as c:
        wait_matching(c)
        with pytest.raises(PolicyTimeout):
            c.predict(OBS)
    time.sleep(0.8)
    assert len(fake.arrivals) == 1


def test_no_server_is_unavailable_and_nothing_is_sent(fake):
    with client(fake, model="m", timeout_s=0.3) as c:  # the peer is up but serves no queryable
        with pytest.raises(PolicyUnavailable, match="nothing was sent"):
            c.predict(OBS)
        assert c.health() == {"live": False, "ready": False, "servers": []}
    assert fake.arrivals == []


def test_streaming_mode_matches_request_ids(fake):
    fake.serve_stream()
    with client(fake, robot_id="r1", model="m", timeout_s=3) as c:
        a = c.predict(OBS)
        assert np.all(a == 3.0)  # not the unrelated all-zeros message
        assert fake.arrivals[0]["model"] == "m"
        fake.mode = (422, "invalid_request")
        with pytest.raises(PolicyRejected):
            c.predict(OBS)
        fake.mode = "hang"
        with pytest.raises(PolicyTimeout):
            c.timeout_s = 0.3
            c.predict(OBS)


def test_arguments_are_checked():
    with pytest.raises(ValueError, match="model"):
        ZenohPolicyClient(connect=["tcp/127.0.0.1:1"])
    with pytest.raises(ValueError, match="key-expression"):
        ZenohPolicyClient("a/b", connect=["tcp/127.0.0.1:1"])


def test_import_client_does_not_import_zenoh():
    code = "import sys, client; print('zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
