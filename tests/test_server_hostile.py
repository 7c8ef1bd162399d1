"""Regression tests for the hostile-input findings (issue "Robustness"): each once gave a 5xx, a dropped
connection, an accepted nonsense header, NaN actions with status 200, or an open admin route."""

from __future__ import annotations

import math
import time
import urllib.parse

import httpx
import numpy as np
import pytest

from client import PolicyClient, PolicyServerError, wire
from client.protocol import accept_response
from devkit.server_harness import ServerThread, query_once_declared
from devkit.servers import default_bundle_dir, request_obs
from server.bundle import read_bundle
from server.config import Settings

MP = {"content-type": "application/msgpack"}


def settings(models_dir, **kw) -> Settings:
    return Settings(
        **{**dict(models_dir=models_dir, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning"), **kw}
    )


@pytest.fixture()
def bundle(models_dir):
    name = next(p for p in models_dir.iterdir()).name
    return read_bundle(next((models_dir / name).iterdir()))


@pytest.fixture()
def srv(models_dir):
    with ServerThread(settings(models_dir)) as s:
        yield s


def lowdim_key(bundle) -> str:
    return next(k for k, s in sorted(bundle.obs_spec.items()) if not s["image"])


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_request_id_never_breaks_the_reply(srv, bundle, fmt):
    obs = request_obs(bundle)
    with httpx.Client(base_url=srv.url, timeout=30) as c:

        def send(rid):
            body = {"obs": obs, "request_id": rid, "seed": 1}
            if fmt == "json":
                return c.post("/v1/predict", json={**body, "obs": {k: v.tolist() for k, v in obs.items()}})
            return c.post("/v1/predict", content=wire.packb(body), headers=MP)

        r = send("€ünïcode-id")  # printable, not Latin-1: served
        assert r.status_code == 200 and urllib.parse.unquote(r.headers["x-request-id"]) == "€ünïcode-id"
        assert r.headers["x-request-id"].isascii()
        for rid in ("a\r\nX-Injected: 1", "nul\x00", "tab\tid", "x" * 129):
            r = send(rid)
            assert r.status_code == 422, (rid, r.status_code)
            err = r.json()["error"] if fmt == "json" else wire.unpackb(r.content)["error"]
            assert err["code"] == "invalid_request" and "request_id" in err["message"]
            assert "x-injected" not in r.headers
        assert c.get("/readyz").status_code == 200
        metrics = c.get("/metrics").text
        assert 'status="500"' not in metrics


@pytest.mark.parametrize("value", [1e35, 3e38, -1e30])
@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_huge_finite_observation_is_a_422_naming_the_key_not_nan_actions(srv, bundle, value, fmt):
    key = lowdim_key(bundle)
    obs = request_obs(bundle)
    obs[key] = np.full_like(obs[key], value)
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        if fmt == "json":
            r = c.post("/v1/predict", json={"obs": {k: v.tolist() for k, v in obs.items()}})
            err = r.json()["error"]
        else:
            r = c.post("/v1/predict", content=wire.packb({"obs": obs}), headers=MP)
            err = wire.unpackb(r.content)["error"]
    assert r.status_code == 422 and err["detail"]["key"] == key and "overflow" in err["message"]


def test_timeout_header_must_be_a_finite_non_negative_number(srv, bundle):
    body = wire.packb({"obs": request_obs(bundle)})
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        for h in ("nan", "inf", "1e400", "-1", "soon"):
            r = c.post("/v1/predict", content=body, headers={**MP, "x-dpag-timeout-ms": h})
            assert r.status_code == 400, (h, r.status_code)
            assert "X-DPAG-Timeout-Ms" in wire.unpackb(r.content)["error"]["message"]
        assert c.post("/v1/predict", content=body, headers={**MP, "x-dpag-timeout-ms": "5000"}).status_code == 200


def test_api_key_alone_also_guards_admin(models_dir, bundle):
    with ServerThread(settings(models_dir, api_key="k-predict")) as s, httpx.Client(base_url=s.url, timeout=30) as c:
        assert c.post("/v1/admin/reload").status_code == 401
        assert c.post("/v1/admin/reload", headers={"authorization": "Bearer wrong"}).status_code == 401
        assert c.post("/v1/admin/reload", headers={"authorization": "Bearer k-predict"}).status_code == 200


def test_readyz_warns_when_zenoh_is_open_beside_an_api_key(models_dir, tmp_path):
    from devkit.server_harness import zenoh_config
    from server.launch import free_port

    cfg = zenoh_config(tmp_path / "z.json5", listen=[f"tcp/127.0.0.1:{free_port()}"])
    with ServerThread(settings(models_dir, api_key="k", zenoh=True, zenoh_config=str(cfg))) as s:
        detail = httpx.get(s.url + "/readyz", timeout=30).json()
    assert "Zenoh predict is open" in detail["zenoh"]["warning"]


class _Client:
    def __init__(self):
        from client import LatencyStats

        self.stats, self.last_response, self.last_timing = LatencyStats(10), None, None


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_clients_refuse_non_finite_actions_with_a_typed_error(bad):
    actions = np.zeros((16, 2), np.float32)
    actions[3, 1] = bad
    with pytest.raises(PolicyServerError, match="non-finite") as e:
        accept_response(_Client(), {"actions": actions, "request_id": "r"}, {"request_id": "r"}, 0.01)
    assert e.value.code == "non_finite_actions"
    assert math.isfinite(accept_response(_Client(), {"actions": np.zeros((16, 2), np.float32)}, {}, 0.0).sum())


def test_policy_client_raises_instead_of_returning_nan(srv, bundle, monkeypatch):
    """End to end: even if the model produced NaN, the server answers 422 and the client raises."""
    entry = srv.registry.entries[bundle.name]
    real = entry.batcher.policy.predict
    monkeypatch.setattr(entry.batcher.policy, "predict", lambda *a: real(*a) * np.float32("nan"))
    with PolicyClient(srv.url, timeout_s=30, max_retries=0) as pc:
        with pytest.raises(Exception) as e:
            pc.predict(request_obs(bundle))
    assert getattr(e.value, "status", None) == 422 and e.value.code == "non_finite_actions"


def test_reload_that_finds_the_served_bundle_corrupted_keeps_serving_it(models_dir, bundle):
    obs = request_obs(bundle)
    with ServerThread(settings(models_dir)) as s, httpx.Client(base_url=s.url, timeout=30) as c:
        before = wire.unpackb(c.post("/v1/predict", content=wire.packb({"obs": obs, "seed": 3}), headers=MP).content)
        onnx = bundle.path / "noise_pred.onnx"
        data = bytearray(onnx.read_bytes())
        data[len(data) // 2] ^= 0xFF
        onnx.write_bytes(bytes(data))  # corrupted on disk while served
        reply = c.post("/v1/admin/reload").json()
        assert [m["version"] for m in reply["models"]] == [bundle.version]
        assert any("sha256" in e for e in reply["errors"]) and any("kept serving" in e for e in reply["errors"])
        after = c.post("/v1/predict", content=wire.packb({"obs": obs, "seed": 3}), headers=MP)
        assert after.status_code == 200
        np.testing.assert_array_equal(wire.unpackb(after.content)["actions"], before["actions"])
        ready = c.get("/readyz")
        assert ready.status_code == 200 and any("kept serving" in e for e in ready.json()["errors"])


def test_a_model_retired_by_reload_is_freed_without_a_gc_pass_after_zenoh_traffic(models_dir, bundle, tmp_path):
    """Reloads under Zenoh load once leaked 240-280 MB per 20: job -> future -> done-callback -> job kept every
    retired model alive until a full garbage collection. With the cycle broken, reference counting frees it."""
    import gc
    import time
    import weakref

    import zenoh

    from devkit.server_harness import zenoh_config
    from server.launch import free_port

    port = free_port()
    cfg = zenoh_config(tmp_path / "s.json5", listen=[f"tcp/127.0.0.1:{port}"])
    ccfg = zenoh_config(tmp_path / "c.json5", connect=[f"tcp/127.0.0.1:{port}"])
    payload = wire.packb({"obs": request_obs(bundle), "seed": 1})
    with (
        ServerThread(settings(models_dir, zenoh=True, zenoh_config=str(cfg), zenoh_prefix="leak")) as s,
        zenoh.open(zenoh.Config.from_file(str(ccfg))) as z,
    ):
        assert query_once_declared(z, f"leak/models/{bundle.name}/predict", payload)[0] == "ok"
        gc.disable()
        try:
            old = s.registry.entries[bundle.name]
            gone = weakref.ref(old.policy)
            for _i in range(5):
                replies = list(z.get(f"leak/models/{bundle.name}/predict", payload=payload, timeout=10))
                assert len(replies) == 1 and replies[0].ok is not None
            batcher = old.batcher
            del old
            assert httpx.post(s.url + "/v1/admin/reload", timeout=30).status_code == 200
            batcher.join(10)
            del batcher
            deadline = time.monotonic() + 5
            while gone() is not None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert gone() is None, [type(r).__name__ for r in gc.get_referrers(gone())]
        finally:
            gc.enable()


def test_an_edited_manifest_is_refused_and_its_digest_is_served(models_dir, bundle):
    import json as _json

    from server.bundle import BundleError, manifest_digest

    with ServerThread(settings(models_dir)) as s:
        info = httpx.get(f"{s.url}/v1/models/{bundle.name}", timeout=30).json()
    assert info["manifest_sha256"] == manifest_digest(bundle.meta) == bundle.meta["manifest_sha256"]
    mj = bundle.path / "model.json"
    meta = _json.loads(mj.read_text())
    meta["normalizer"]["action"]["offset"][0] += 1.0  # served silently before
    mj.write_text(_json.dumps(meta, indent=2))
    with pytest.raises(BundleError, match="changed after it was written"):
        read_bundle(bundle.path)


def test_zenoh_config_caps_the_message_size_at_the_transport(models_dir, tmp_path):
    from devkit.server_harness import zenoh_config
    from server.zenoh_config import make_config, message_cap

    s = settings(models_dir, zenoh=True, max_body_bytes=1 << 20)
    cap = int(make_config(s).get_json("transport/link/rx/max_message_size"))
    assert cap == message_cap(s) == 2 << 20
    # a config file's cap is lowered to the server's, never raised
    for file_cap, served in ((None, 2 << 20), (1 << 30, 2 << 20), (1 << 20, 1 << 20)):
        extra = {} if file_cap is None else {"transport": {"link": {"rx": {"max_message_size": file_cap}}}}
        cfg = zenoh_config(tmp_path / "z.json5", listen=["tcp/127.0.0.1:7447"], extra=extra)
        got = make_config(settings(models_dir, zenoh=True, zenoh_config=cfg, max_body_bytes=1 << 20))
        assert int(got.get_json("transport/link/rx/max_message_size")) == served, file_cap


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_a_map_with_a_million_keys_is_refused_at_decode_with_a_small_error(srv, bundle, fmt):
    import json as _json

    import msgpack

    big = {f"k{i}": 0 for i in range(200_000)}
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        if fmt == "msgpack":
            r = c.post("/v1/predict", content=msgpack.packb({"obs": big}), headers=MP)
        else:
            r = c.post(
                "/v1/predict", content=_json.dumps({"obs": big}).encode(), headers={"content-type": "application/json"}
            )
        assert r.status_code == 400 and len(r.content) < 4096, (r.status_code, len(r.content))
        many = {f"k{i}": 0 for i in range(500)}  # under the map limit: a 422, capped
        r = c.post("/v1/predict", content=msgpack.packb({"obs": many}), headers=MP)
        assert r.status_code == 422 and len(r.content) < 4096 and "more" in wire.unpackb(r.content)["error"]["message"]


@pytest.mark.slow
def test_rss_stays_flat_over_reloads_under_zenoh_load(tmp_path):
    """Finding 5: reloads under Zenoh load kept every retired model (240-280 MB per 20 reloads). After the first
    reloads (two models coexist during a swap), 30 more reloads under load add < 10% RSS, and the retired models
    are freed."""
    import gc
    import threading
    import time
    import weakref

    from client import ZenohPolicyClient
    from devkit.server_harness import copy_bundle, free_port, zenoh_config

    def rss_mb() -> float:
        return int(next(ln for ln in open("/proc/self/status") if ln.startswith("VmRSS")).split()[1]) / 1024

    src = default_bundle_dir()
    bundle = read_bundle(src)
    copy_bundle(src, tmp_path / "models")
    port = free_port()
    cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{port}"])
    s = settings(tmp_path / "models", zenoh=True, zenoh_config=cfg, zenoh_prefix="rss")
    with ServerThread(s) as srv, httpx.Client(base_url=srv.url, timeout=60) as admin:
        stop = threading.Event()

        def load():
            c = ZenohPolicyClient(bundle.name, prefix="rss", connect=[f"tcp/127.0.0.1:{port}"], timeout_s=30)
            obs = request_obs(bundle)
            while not stop.is_set():
                c.predict(obs)
            c.close()

        clients = [threading.Thread(target=load) for _ in range(2)]
        [t.start() for t in clients]
        try:
            for _ in range(5):
                assert admin.post("/v1/admin/reload").status_code == 200
            time.sleep(1.0)
            start = rss_mb()
            retired = []
            for _ in range(30):
                retired.append(weakref.ref(srv.registry.entries[bundle.name].policy))
                assert admin.post("/v1/admin/reload").status_code == 200
            time.sleep(1.0)
            end = rss_mb()
        finally:
            stop.set()
            [t.join(30) for t in clients]
        time.sleep(1.0)  # the last retired batcher finishes what it held
        gc.collect()
        live = sum(r() is not None for r in retired)
    assert live <= 1, f"{live} of 30 retired models still alive"
    assert end < 1.10 * start, f"RSS {start:.0f} MB -> {end:.0f} MB over 30 reloads"


def test_a_long_request_id_or_model_name_is_never_echoed_whole(models_dir, bundle, tmp_path):
    """A 422 for a 100,000-character request_id once repeated it whole (100 kB); every transport now answers
    within the fuzz test's 8 KB, and the metrics' model label never takes a peer's text."""
    import json as _json

    import zenoh
    from websockets.sync.client import connect

    from devkit.server_harness import query_once_declared, zenoh_config
    from server.launch import free_port

    port = free_port()
    cfg = zenoh_config(tmp_path / "s.json5", listen=[f"tcp/127.0.0.1:{port}"])
    ccfg = zenoh_config(tmp_path / "c.json5", connect=[f"tcp/127.0.0.1:{port}"])
    long_id, long_name = "x" * 100_000, "m" * 100_000
    payload = wire.packb({"obs": request_obs(bundle), "request_id": long_id})
    with (
        ServerThread(settings(models_dir, zenoh=True, zenoh_config=str(cfg), zenoh_prefix="echo")) as s,
        zenoh.open(zenoh.Config.from_file(str(ccfg))) as z,
    ):
        r = httpx.post(s.url + "/v1/predict", content=payload, headers=MP, timeout=30)
        assert r.status_code == 422 and len(r.content) < 8192 and len(r.headers.get("x-request-id", "")) <= 128
        with connect(s.url.replace("http", "ws") + "/", max_size=None) as ws:
            ws.recv()  # the model info
            ws.send(payload)
            reply = ws.recv()
        assert "request_id" in _json.loads(reply)["error"]["message"] and len(reply) < 8192
        kind, body = query_once_declared(z, f"echo/models/{bundle.name}/predict", payload)
        assert kind == "err" and body["error"]["detail"]["status"] == 422 and len(wire.packb(body)) < 8192
        got = []
        sub = z.declare_subscriber("echo/robots/r1/actions", lambda sample: got.append(sample.payload.to_bytes()))
        for extra in ({"request_id": long_id}, {"model": long_name}):
            z.put("echo/robots/r1/obs", wire.packb({"obs": request_obs(bundle), **extra}))
        deadline = time.monotonic() + 10
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
        assert len(got) == 2 and all(len(g) < 8192 for g in got), [len(g) for g in got]
        assert wire.unpackb(got[1])["error"]["code"] == "unknown_model"
        metrics = httpx.get(s.url + "/metrics", timeout=30).text
    assert "mmm" not in metrics and 'model="_unknown"' in metrics


@pytest.mark.slow
def test_server_memory_levels_off_under_a_repeated_hostile_zenoh_corpus():
    """The same hostile corpus (devkit.zenoh_hostile, with its framing cases and a new robot id every message) six
    times against one server: RSS once went 127 -> 221 -> 245 -> 248 MB; the last repeat must add under 2% of what
    the first added."""
    from client.protocol import ModelInfo
    from devkit.servers import default_bundle_dir, serving
    from devkit.zenoh_hostile import HostilePeer, repeats

    info = ModelInfo.from_info(read_bundle(default_bundle_dir()).public_info())
    with serving(default_bundle_dir()) as srv:
        peer = HostilePeer(srv.zenoh_endpoint, "dpag", info.name)
        try:
            rows = list(repeats(peer, info, srv.proc.pid, 6))
        finally:
            peer.close()
    rss = [r[1] for r in rows]
    first, last = rss[1] - rss[0], rss[-1] - rss[-2]
    assert all(r[2].silent == 0 for r in rows[1:]), "every payload under the cap gets an answer"
    shown = f"RSS per repeat {[round(x, 1) for x in rss]} MB"
    assert last < 0.02 * first, f"{shown}: the last added {last:.1f} MB"
    # the landed code's second repeat alone added 19-27% of the first (fragmented arenas)
    assert rss[-1] - rss[1] < 0.15 * first, f"{shown}: repeats 2-6 added {rss[-1] - rss[1]:.1f} MB"
