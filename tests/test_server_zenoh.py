"""The Zenoh transport in the server process: queryable predict, streaming obs -> actions, liveliness,
TLS + user/password.

Peer mode, multicast scouting off, explicit tcp/127.0.0.1:<free port> (tls/... for the TLS test) endpoints.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh

from client import wire
from devkit.server_harness import ServerThread, free_port, query, query_once_declared, zenoh_config
from devkit.servers import request_obs
from server.bundle import read_bundle, write_bundle
from server.config import Settings
from server.runtime import OrtPolicy

MP = {"content-type": "application/msgpack"}


def zsettings(models_dir, cfg, **kw) -> Settings:
    return Settings(
        models_dir=models_dir,
        max_queue_delay_ms=0.0,
        ort_intra_threads=1,
        log_level="warning",
        zenoh=True,
        zenoh_config=cfg,
        zenoh_prefix="dpagtest",
        server_id="replica-a",
        **kw,
    )


@pytest.fixture()
def bundle(models_dir):
    name = next(p for p in models_dir.iterdir()).name
    return read_bundle(next((models_dir / name).iterdir()))


def wait_for(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.02)


def test_zenoh_predict_stream_liveliness_and_errors(models_dir, bundle, tmp_path):
    port = free_port()
    cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{port}"])
    ccfg = zenoh_config(tmp_path / "client.json5", connect=[f"tcp/127.0.0.1:{port}"])
    obs = request_obs(bundle, 4)
    pol = OrtPolicy(bundle, intra_op_threads=1)
    want = pol.predict(
        {k: v[None] for k, v in obs.items()}, pol.noise([21], bundle.default_steps), bundle.default_steps
    )[0]
    key = f"dpagtest/models/{bundle.name}/predict"
    with ServerThread(zsettings(models_dir, cfg)) as srv, zenoh.open(zenoh.Config.from_file(str(ccfg))) as z:
        assert httpx.get(srv.url + "/readyz").json()["zenoh"] == {"up": True, "error": None}
        # liveliness token of this replica
        wait_for(
            lambda: (
                [str(r.ok.key_expr) for r in z.liveliness().get("dpagtest/servers/*", timeout=2) if r.ok]
                == ["dpagtest/servers/replica-a"]
            )
        )
        kind, body = query(z, key, wire.packb({"obs": obs, "seed": 21, "request_id": "zq1", "obs_timestamp": 1.25}))
        assert kind == "ok" and body["request_id"] == "zq1" and body["obs_timestamp"] == 1.25
        assert body["actions"].shape == (bundle.horizon, bundle.action_dim) and body["actions"].dtype == np.float32
        np.testing.assert_allclose(body["actions"], want, atol=1e-5)
        # identical to HTTP for the same seed
        r = httpx.post(srv.url + "/v1/predict", content=wire.packb({"obs": obs, "seed": 21}), headers=MP)
        np.testing.assert_array_equal(wire.unpackb(r.content)["actions"], body["actions"])
        # errors are the error map, as error replies
        kind, body = query(z, key, b"\xc1garbage")
        assert kind == "err" and body["error"]["code"] == "bad_request" and body["error"]["detail"]["status"] == 400
        kind, body = query(z, key, wire.packb({"obs": {}, "request_id": "bad1"}))
        assert kind == "err" and body["error"]["detail"] == {
            **body["error"]["detail"],
            "status": 422,
            "request_id": "bad1",
        }
        assert "missing key(s)" in body["error"]["message"]
        kind, body = query(z, key, wire.packb({"obs": obs, "num_inference_steps": 0}))
        assert kind == "err" and "num_inference_steps" in body["error"]["message"]
        assert query(z, "dpagtest/models/nope/predict", wire.packb({"obs": obs}), timeout=0.5) is None

        # streaming: obs on robots/<id>/obs -> chunk on robots/<id>/actions
        got, cv = [], threading.Condition()

        def on_actions(sample):
            with cv:
                got.append(wire.unpackb(sample.payload.to_bytes()))
                cv.notify_all()

        sub = z.declare_subscriber("dpagtest/robots/r7/actions", on_actions)
        pub = z.declare_publisher("dpagtest/robots/r7/obs")
        wait_for(lambda: pub.matching_status.matching)

        def send(msg: dict) -> dict:
            with cv:
                n = len(got)
                pub.put(wire.packb(msg))
                assert cv.wait_for(lambda: len(got) > n, timeout=10), "no message on the actions key"
                return got[-1]

        m = send({"obs": obs, "seed": 21, "request_id": "s1"})
        assert m["request_id"] == "s1"
        np.testing.assert_allclose(m["actions"], want, atol=1e-5)
        m = send({"obs": {"nope": np.zeros(1, np.float32)}, "request_id": "s2"})
        assert m["error"]["code"] == "invalid_request" and m["error"]["detail"]["request_id"] == "s2"
        assert "nope" in m["error"]["message"]
        m = send({"obs": obs, "seed": 21, "request_id": "s3", "model": bundle.name})
        assert m["request_id"] == "s3" and m["model"] == bundle.name
        m = send({"obs": obs, "request_id": "s4", "model": "nope"})
        assert m["error"]["code"] == "unknown_model"
        sub.undeclare()
        pub.undeclare()
        text = httpx.get(srv.url + "/metrics").text
        assert re.search(
            rf'dpag_requests_total{{model="{bundle.name}",server_id="[^"]+",status="200",transport="zenoh"}}', text
        )
        assert 'status="422",transport="zenoh"' in text


def test_zenoh_reload_redeclares_queryables(models_dir, bundle, tmp_path):
    port = free_port()
    cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{port}"])
    ccfg = zenoh_config(tmp_path / "client.json5", connect=[f"tcp/127.0.0.1:{port}"])
    obs = wire.packb({"obs": request_obs(bundle)})
    with ServerThread(zsettings(models_dir, cfg)) as srv, zenoh.open(zenoh.Config.from_file(str(ccfg))) as z:
        assert query(z, f"dpagtest/models/{bundle.name}/predict", obs)[0] == "ok"
        # serve the same graphs under another name only
        meta = {k: v for k, v in bundle.meta.items() if k != "files"}
        meta["name"] = "other"
        write_bundle(models_dir / "other" / bundle.version, meta, {f: bundle.path / f for f in bundle.meta["files"]})
        shutil.rmtree(models_dir / bundle.name)
        assert httpx.post(srv.url + "/v1/admin/reload").json()["models"][0]["name"] == "other"
        kind, body = query_once_declared(z, "dpagtest/models/other/predict", obs)
        assert kind == "ok" and body["model"] == "other"
        assert query(z, f"dpagtest/models/{bundle.name}/predict", obs, timeout=0.5) is None


def _make_certs(d):
    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=dpag-test-ca",
    )
    run(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
        "-subj",
        "/CN=localhost",
    )
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n"
    )
    run(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "server.pem",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
    )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI to make a throwaway CA")
def test_zenoh_tls_and_user_password(models_dir, bundle, tmp_path):
    _make_certs(tmp_path)
    (tmp_path / "users.txt").write_text("robot:s3cret\n")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    server_cfg = zenoh_config(
        tmp_path / "server.json5",
        listen=[ep],
        extra={
            "transport": {
                "link": {
                    "tls": {
                        "listen_private_key": str(tmp_path / "server.key"),
                        "listen_certificate": str(tmp_path / "server.pem"),
                    }
                },
                "auth": {
                    "usrpwd": {
                        "user": "dpag-server",
                        "password": "server-pw",
                        "dictionary_file": str(tmp_path / "users.txt"),
                    }
                },
            }
        },
    )

    def client_cfg(name, password, ca=True):
        link = {"tls": {"root_ca_certificate": str(tmp_path / "ca.pem")}} if ca else {}
        return zenoh_config(
            tmp_path / f"{name}.json5",
            connect=[ep],
            extra={"transport": {"link": link, "auth": {"usrpwd": {"user": "robot", "password": password}}}},
        )

    payload = wire.packb({"obs": request_obs(bundle), "seed": 3})
    key = f"dpagtest/models/{bundle.name}/predict"
    with ServerThread(zsettings(models_dir, server_cfg)) as srv:
        assert httpx.get(srv.url + "/readyz").status_code == 200
        with zenoh.open(zenoh.Config.from_file(str(client_cfg("good", "s3cret")))) as z:
            kind, body = query(z, key, payload)
            assert kind == "ok" and body["actions"].shape == (bundle.horizon, bundle.action_dim)
        # a wrong password, or a client that does not trust the server's CA, gets no session at all
        for name, pw, ca in (("wrong-password", "guess", True), ("no-ca", "s3cret", False)):
            with zenoh.open(zenoh.Config.from_file(str(client_cfg(name, pw, ca)))) as z:
                assert query(z, key, payload, timeout=1.0) is None
                assert list(z.info.peers_zid()) == []


def test_zenoh_that_cannot_open_leaves_http_up_but_not_ready(models_dir, bundle, tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{taken.getsockname()[1]}"])
        with ServerThread(zsettings(models_dir, cfg)) as srv, httpx.Client(base_url=srv.url) as c:
            r = c.get("/readyz")
            assert r.status_code == 503 and "zenoh is not up" in r.json()["error"]["message"]
            assert "Address already in use" in r.json()["error"]["message"]
            assert c.get("/healthz").status_code == 200
            assert (
                c.post("/v1/predict", content=wire.packb({"obs": request_obs(bundle)}), headers=MP).status_code == 200
            )


def test_zenoh_client_refuses_a_request_over_the_server_limit_promptly_and_unsent(models_dir, bundle, tmp_path):
    """Above the server's Zenoh message cap a payload gets no answer at all (the link drops it); the client
    reads the server's body limit from the model's info and answers 413 itself, without sending."""
    import numpy as np

    from client import PolicyRejected, ZenohPolicyClient

    port = free_port()
    cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{port}"])
    big = {**request_obs(bundle), "big": np.zeros(48_000_000, np.uint8)}
    with ServerThread(zsettings(models_dir, cfg, max_body_bytes=1 << 20)) as srv:
        assert httpx.get(f"{srv.url}/v1/models/{bundle.name}").json()["max_body_bytes"] == 1 << 20
        for mode in ({}, {"robot_id": "r-big"}):
            c = ZenohPolicyClient(
                bundle.name, prefix="dpagtest", connect=[f"tcp/127.0.0.1:{port}"], timeout_s=10, **mode
            )
            with pytest.raises(PolicyRejected) as e:
                c.predict(big)
            # a typed 413, not the PolicyTimeout that silence above the cap would give after timeout_s
            assert e.value.status == 413 and e.value.code == "payload_too_large"
            assert c.predict(request_obs(bundle)).shape == (bundle.horizon, bundle.action_dim)
            c.close()
        metrics = httpx.get(srv.url + "/metrics").text
    assert 'status="413"' not in metrics  # refused at the robot, never sent


def test_the_config_generator_with_usrpwd_refuses_a_peer_without_the_credentials(models_dir, bundle, tmp_path):
    from server import zenoh_config as zc

    users = tmp_path / "users.txt"
    users.write_text("robot:s3cret\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "server.json5"
    assert zc.main(["--listen", ep, "--usrpwd", str(users), "--out", str(cfg)]) == 0
    assert zc.access(zenoh.Config.from_file(str(cfg))).authentication is not None
    payload = wire.packb({"obs": request_obs(bundle), "seed": 3})
    key = f"dpagtest/models/{bundle.name}/predict"
    with ServerThread(zsettings(models_dir, cfg)):
        good = {"transport": {"auth": {"usrpwd": {"user": "robot", "password": "s3cret"}}}}
        with zenoh.open(
            zenoh.Config.from_file(str(zenoh_config(tmp_path / "good.json5", connect=[ep], extra=good)))
        ) as z:
            assert query_once_declared(z, key, payload)[0] == "ok"
        for name, extra in (
            ("none", None),
            ("wrong", {"transport": {"auth": {"usrpwd": {"user": "robot", "password": "guess"}}}}),
        ):
            with zenoh.open(
                zenoh.Config.from_file(str(zenoh_config(tmp_path / f"{name}.json5", connect=[ep], extra=extra)))
            ) as z:
                assert query(z, key, payload, timeout=1.0) is None
                assert list(z.info.peers_zid()) == []
    users.write_text("no password here\n")
    with pytest.raises(SystemExit):
        zc.main(["--listen", ep, "--usrpwd", str(users), "--out", str(cfg)])


def test_a_streamed_frame_decoded_after_a_newer_one_arrived_is_dropped_not_answered(
    models_dir, bundle, tmp_path, monkeypatch
):
    """JPEG observations are validated on the decode pool; when a robot's older frame finishes decoding after its
    newer one arrived, the robot is answered for the newer only, never for the stale frame."""
    from client import jpeg

    key = next(k for k, s in bundle.obs_spec.items() if s["image"])
    obs = request_obs(bundle)
    slow, fast = jpeg.encode(obs[key], 95), jpeg.encode(obs[key], 60)
    real = jpeg.decode

    def decode(value, shape):
        if value == slow:
            time.sleep(1.5)
        return real(value, shape)

    monkeypatch.setattr(jpeg, "decode", decode)
    port = free_port()
    cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{port}"])
    ccfg = zenoh_config(tmp_path / "client.json5", connect=[f"tcp/127.0.0.1:{port}"])
    with ServerThread(zsettings(models_dir, cfg)) as srv, zenoh.open(zenoh.Config.from_file(str(ccfg))) as z:
        got = []
        sub = z.declare_subscriber(
            "dpagtest/robots/r9/actions", lambda s: got.append(wire.unpackb(s.payload.to_bytes()))
        )
        pub = z.declare_publisher("dpagtest/robots/r9/obs")
        wait_for(lambda: pub.matching_status.matching)
        pub.put(wire.packb({"obs": {**obs, key: slow}, "request_id": "older"}))
        time.sleep(0.2)  # the older frame is decoding
        pub.put(wire.packb({"obs": {**obs, key: fast}, "request_id": "newer"}))
        wait_for(lambda: got, timeout=10)
        time.sleep(2.0)  # the older frame's decode ends meanwhile
        assert [m["request_id"] for m in got] == ["newer"]
        assert srv.app.state.zenoh._arrived == {}  # the robot is forgotten once answered
        sub.undeclare()
