"""End to end: the client and ActionChunker against real ``uvicorn server.app:app`` subprocesses on 127.0.0.1
(HTTP and Zenoh on one server), serving the tiny model trained in this test session (``tiny_bundle``).

What each test exercises is said in its docstring. The "slow server" is the real server behind a small
delaying TCP proxy written here (every byte from the server to the client is held back ``delay`` seconds).
No timed asserts: periods are checked structurally (``act`` never blocked more than 1.5 periods; ticks counted).
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from client import (ActionChunker, PolicyClient, PolicyRejected, PolicyTimeout, PolicyUnavailable,
                    ZenohPolicyClient)
from client import wire

REPO = Path(__file__).resolve().parents[1]


sys.path.insert(0, str(REPO / "bench"))
from robot_loop import DelayProxy, ServerProcess  # noqa: E402  (the bench's server runner and delaying proxy)


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def models_dir(tiny_bundle) -> Path:
    return Path(tiny_bundle).parent.parent


@pytest.fixture(scope="module")
def meta(tiny_bundle) -> dict:
    return json.loads((Path(tiny_bundle) / "model.json").read_text())


@pytest.fixture(scope="module")
def server(models_dir, tmp_path_factory):
    s = ServerProcess(models_dir, tmp_path_factory.mktemp("server")).start()
    try:
        yield s.wait_ready()
    finally:
        s.stop()


def make_obs(meta: dict, tick: int = 0, stacked: bool = True) -> dict:
    """An observation of the model's spec; the first low-dim value encodes ``tick`` (unique for 200 ticks)."""
    rng = np.random.default_rng(tick)
    out = {}
    first = True
    for k, s in sorted(meta["obs_spec"].items()):
        shape = ([meta["n_obs_steps"]] if stacked else []) + list(s["shape"])
        if s["dtype"] == "uint8":
            out[k] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            v = rng.uniform(-0.5, 0.5, shape).astype(np.float32)
            if first and not s.get("image"):
                v.reshape(-1, s["shape"][-1])[..., 0] = (tick % 200) / 100.0 - 1.0
                first = False
            out[k] = v
    return out


def obs_tick(meta: dict, obs: dict) -> int:
    """Inverse of make_obs's tick encoding, on the newest step of a stacked observation."""
    k = next(k for k, s in sorted(meta["obs_spec"].items()) if not s.get("image") and s["dtype"] != "uint8")
    return int(round((float(obs[k][-1].reshape(-1)[0]) + 1.0) * 100.0))


class Recorder:
    """Wraps a client: remembers (tick of the observation, chunk) of every answered predict."""

    def __init__(self, policy, meta):
        self.policy, self.meta = policy, meta
        self.chunks: list[tuple[int, np.ndarray]] = []
        self.lock = threading.Lock()

    def predict(self, obs, **kw):
        a = self.policy.predict(obs, **kw)
        with self.lock:
            self.chunks.append((obs_tick(self.meta, obs), a.copy()))
        return a


def paced_loop(chunker: ActionChunker, meta: dict, ticks: int, on_tick=None):
    """A robot loop at chunker.control_hz of wall time on synthetic tick-encoded observations."""
    return paced_loop_from(chunker, meta, 0, ticks, on_tick)


def paced_loop_from(chunker: ActionChunker, meta: dict, first: int, ticks: int, on_tick=None):
    period = chunker.period_s
    executed, act_s, sources = [], [], []
    start = time.perf_counter()
    nxt = start
    for t in range(first, first + ticks):
        a = chunker.act(make_obs(meta, t, stacked=False))
        executed.append(a)
        act_s.append(chunker.last_step.act_s)
        sources.append(chunker.last_step.source)
        if on_tick is not None:
            on_tick(t)
        nxt += period
        time.sleep(max(0.0, nxt - time.perf_counter()))
        nxt = max(nxt, time.perf_counter() - period)  # an overrun restarts the schedule (no catch-up burst)
    return executed, act_s, sources


def assert_no_stale_action(executed, sources, rec: Recorder, meta: dict, n_action_steps: int):
    """Every action served from a chunk equals the row of a chunk predicted *for that tick*."""
    offset = meta["n_obs_steps"] - 1
    checked = 0
    for t, (a, src) in enumerate(zip(executed, sources)):
        if src != "chunk":
            continue
        ok = any(0 <= t - k < n_action_steps and np.allclose(a, chunk[offset + t - k], atol=1e-6)
                 for k, chunk in rec.chunks)
        assert ok, f"tick {t} executed an action that no chunk predicted for tick {t}"
        checked += 1
    return checked


# ---------------------------------------------------------------------------------------------- HTTP
def test_http_predict_info_health_and_server_metrics(server, meta):
    """Real server over HTTP: predict shape/dtype, seeded reproducibility, info, health, /metrics counts."""
    before = server.requests_total("http", "200")
    with PolicyClient(server.url, model=meta["name"], timeout_s=10) as c:
        a = c.predict(make_obs(meta), seed=5)
        b = c.predict(make_obs(meta), seed=5, obs_timestamp=1.5)
        assert a.shape == (meta["horizon"], meta["action_dim"]) and a.dtype == np.float32
        assert np.array_equal(a, b) and c.last_response["obs_timestamp"] == 1.5
        assert c.predict(make_obs(meta), num_inference_steps=2).shape == a.shape
        assert c.info()["obs_spec"] == meta["obs_spec"]
        assert c.health()["ready"] is True
        s = c.stats.summary()
        assert s["round_trip_ms"]["n"] == 3 and s["server_ms"]["n"] == 3 and s["inference_ms"]["p50"] > 0
    with PolicyClient(server.url, timeout_s=10) as c:                       # default model: POST /v1/predict
        assert c.predict(make_obs(meta)).shape == a.shape
    assert server.requests_total("http", "200") - before == 4


def test_http_typed_errors_from_the_real_server(server, meta):
    """422 / 404 / 415 / 400 provoked on the real server; each is one arrival (not resent)."""
    c = PolicyClient(server.url, model=meta["name"], timeout_s=10)
    obs = make_obs(meta)
    k = next(iter(sorted(obs)))
    bad = dict(obs, **{k: obs[k][..., :0] if obs[k].shape[-1] > 1 else obs[k][:0]})
    before = server.requests_total("http")
    with pytest.raises(PolicyRejected) as ei:
        c.predict(bad)
    assert ei.value.status == 422 and k in ei.value.message
    with pytest.raises(PolicyRejected) as ei:
        c.predict({**obs, "bogus": np.zeros(1, np.float32)})
    assert ei.value.status == 422 and "bogus" in ei.value.message
    with pytest.raises(PolicyRejected) as ei:
        PolicyClient(server.url, model="no_such_model", timeout_s=10).predict(obs)
    assert ei.value.status == 404
    with pytest.raises(PolicyRejected) as ei:
        c.predict(obs, num_inference_steps=10_000)
    assert ei.value.status == 422 and "num_inference_steps" in ei.value.message
    assert server.requests_total("http") - before == 4
    # content type and undecodable bodies: what another client could send; the same typed errors
    import http.client as hc
    from client.errors import error_from_body

    conn = hc.HTTPConnection("127.0.0.1", server.port, timeout=10)
    for ctype, body, status in (("text/plain", b"hi", 415), ("application/msgpack", b"\xc1", 400)):
        conn.request("POST", f"/v1/models/{meta['name']}/predict", body=body, headers={"Content-Type": ctype})
        r = conn.getresponse()
        err = error_from_body(r.status, wire.unpackb(r.read()) if "msgpack" in r.getheader("content-type")
                              else json.loads(r.read()))
        assert r.status == status and isinstance(err, PolicyRejected) and err.code
    conn.close()


@pytest.fixture(scope="module")
def strict_server(models_dir, tmp_path_factory):
    """API key set, 4 KiB body limit, queue of 1 whose batches gather 300 ms, 1 ms request deadline:
    every valid request is queued past its deadline (504); a second one meanwhile finds the queue full (503)."""
    s = ServerProcess(models_dir, tmp_path_factory.mktemp("strict"), zenoh=False,
                      env={"DPAG_API_KEY": "s3cret", "DPAG_MAX_BODY_BYTES": "4096", "DPAG_QUEUE_CAPACITY": "1",
                           "DPAG_MAX_QUEUE_DELAY_MS": "300", "DPAG_REQUEST_TIMEOUT_MS": "1"}).start()
    try:
        yield s.wait_ready()
    finally:
        s.stop()


def test_http_auth_size_queue_and_deadline_errors(strict_server, meta):
    """401 / 413 / 504 / 503 on the real server; 504 and 503-with-Retry-After are counted at the server."""
    s = strict_server
    obs = make_obs(meta)
    with pytest.raises(PolicyRejected) as ei:
        PolicyClient(s.url, model=meta["name"], timeout_s=10).predict(obs)
    assert ei.value.status == 401 and ei.value.code == "unauthorized"
    with pytest.raises(PolicyRejected) as ei:
        PolicyClient(s.url, model=meta["name"], api_key="wrong", timeout_s=10).predict(obs)
    assert ei.value.status == 401
    c = PolicyClient(s.url, model=meta["name"], api_key="s3cret", timeout_s=10, max_retries=3)
    with pytest.raises(PolicyRejected) as ei:
        c.predict({**obs, "big": np.zeros(8192, np.uint8)})
    assert ei.value.status == 413
    before = s.requests_total("http", "504")
    with pytest.raises(PolicyTimeout) as ei:
        c.predict(obs)                                   # queued 300 ms > its 1 ms deadline: never computed
    assert ei.value.status == 504 and ei.value.code == "deadline_exceeded"
    assert s.requests_total("http", "504") - before == 1  # a 504 is not resent
    # 503 queue_full: one request sits in the queue (300 ms gather), the other finds it full
    errors: list = []

    def first():
        try:
            PolicyClient(s.url, model=meta["name"], api_key="s3cret", timeout_s=10).predict(obs)
        except Exception as e:  # noqa: BLE001
            errors.append(e)

    th = threading.Thread(target=first)
    th.start()
    time.sleep(0.1)
    no_retry = PolicyClient(s.url, model=meta["name"], api_key="s3cret", timeout_s=10, max_retries=0)
    before = s.requests_total("http", "503")
    with pytest.raises(PolicyUnavailable) as ei:
        no_retry.predict(obs)
    th.join()
    assert ei.value.status == 503 and ei.value.code == "queue_full" and ei.value.retry_after_s >= 1
    assert s.requests_total("http", "503") - before == 1
    assert isinstance(errors[0], PolicyTimeout)


# ---------------------------------------------------------------------------------------------- Zenoh
def zenoh_client(server, meta, **kw):
    return ZenohPolicyClient(kw.pop("model", meta["name"]), connect=[f"tcp/127.0.0.1:{kw.pop('port', server.zenoh_port)}"],
                             timeout_s=kw.pop("timeout_s", 10), **kw)


def test_zenoh_query_and_stream_against_the_real_server(server, meta):
    """Real server over Zenoh: queryable and robot stream, typed error replies, /metrics counts zenoh."""
    before = server.requests_total("zenoh", "200")
    with zenoh_client(server, meta) as c:
        a = c.predict(make_obs(meta), seed=5)
        assert a.shape == (meta["horizon"], meta["action_dim"])
        with PolicyClient(server.url, model=meta["name"], timeout_s=10) as h:
            assert np.array_equal(a, h.predict(make_obs(meta), seed=5))   # same seed, same chunk on both
        with pytest.raises(PolicyRejected) as ei:
            c.predict({**make_obs(meta), "bogus": np.zeros(1, np.float32)})
        assert ei.value.status == 422 and "bogus" in ei.value.message
        assert c.health()["live"] and c.stats.summary()["server_ms"]["n"] == 1
    with zenoh_client(server, meta, robot_id="ur5-test") as st:
        b = st.predict(make_obs(meta), seed=5)
        assert np.array_equal(a, b)
        with pytest.raises(PolicyRejected):
            st.predict({**make_obs(meta), "bogus": np.zeros(1, np.float32)})
    assert server.requests_total("zenoh", "200") - before == 2


# ---------------------------------------------------------------------------------------------- chunker + real server
def chunker_for(policy, meta, hz: float, **kw) -> ActionChunker:
    return ActionChunker(policy, meta["n_action_steps"], hz, n_obs_steps=meta["n_obs_steps"],
                         hold_action=np.zeros(meta["action_dim"]), **kw)


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_slow_server_loop_keeps_its_period_and_executes_no_stale_action(server, meta, transport):
    """The real server behind a proxy delaying every answer by 2.5 ticks (more than a tick, less than a chunk):
    the 10 Hz loop is never blocked beyond a tick, stale actions are dropped, none is executed."""
    hz = 10.0
    delay = 2.5 / hz
    assert delay < meta["n_action_steps"] / hz
    proxy = DelayProxy(server.port if transport == "http" else server.zenoh_port, delay)
    try:
        if transport == "http":
            client = PolicyClient(f"http://127.0.0.1:{proxy.port}", model=meta["name"], timeout_s=10)
        else:
            client = zenoh_client(server, meta, port=proxy.port)
        rec = Recorder(client, meta)
        ch = chunker_for(rec, meta, hz, prefetch_ticks=meta["n_action_steps"] - 1)
        ch.warmup(make_obs(meta, 0, stacked=False))
        executed, act_s, sources = paced_loop(ch, meta, 30)
        s = ch.stats()
        ch.close()
        client.close()
    finally:
        proxy.close()
    assert max(act_s) < 1.5 / hz                     # structural: act() never held the loop beyond a tick
    assert s["chunks_received"] >= 3 and s["errors"] == 0
    assert s["actions_dropped_stale"] > 0            # answers came ticks after their observation...
    assert assert_no_stale_action(executed, sources, rec, meta, meta["n_action_steps"]) > 0  # ...none ran late
    assert min(rt for rt in client.stats.values("round_trip_ms")) >= delay * 1e3


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_server_killed_mid_loop_holds_then_resumes_with_fresh_chunks(models_dir, meta, tmp_path, transport):
    """SIGKILL the real server in the middle of a 10 Hz loop, restart it on the same port(s): the chunker holds
    the last target (typed errors reported, loop never blocked beyond a tick), then runs fresh chunks again."""
    srv = ServerProcess(models_dir, tmp_path, zenoh=transport == "zenoh").start().wait_ready()
    hz = 10.0
    if transport == "http":
        client = PolicyClient(srv.url, model=meta["name"], timeout_s=2, max_retries=2)
    else:
        client = zenoh_client(srv, meta, timeout_s=2)
    rec = Recorder(client, meta)
    ch = chunker_for(rec, meta, hz)
    events: dict = {}

    def on_tick(t):
        if t == 10:
            srv.kill()
            events["killed_at"] = t

            def restart():
                time.sleep(1.0)
                srv.start()
            threading.Thread(target=restart, daemon=True).start()
        if "killed_at" in events and "error" not in events and ch.last_error is not None:
            events["error"] = ch.last_error
        if "killed_at" in events and t > 10 and not ch.holding and "hold_seen" in events and "resumed" not in events:
            events["resumed"] = t
        if "killed_at" in events and ch.holding:
            events["hold_seen"] = t

    try:
        ch.warmup(make_obs(meta, 0, stacked=False))
        ticks = 0
        executed, act_s, sources = [], [], []
        while "resumed" not in events or ticks < events["resumed"] + 10:
            assert ticks < 600, f"no fresh chunk within 60 s of the restart:\n{srv.log()}"
            e, a, s = paced_loop_from(ch, meta, ticks, 10, on_tick)
            executed += e; act_s += a; sources += s
            ticks += 10
        stats = ch.stats()
        assert srv.requests_total(transport, "200") >= 1   # the restarted server answered
    finally:
        ch.close()
        client.close()
        srv.stop()
    assert isinstance(events["error"], PolicyUnavailable)
    held = [a for a, src in zip(executed, sources) if src == "hold"]
    assert held and all(np.array_equal(h, held[0]) for h in held)   # one target held through the outage
    assert all(src == "chunk" for src in sources[events["resumed"]:])
    assert max(act_s) < 1.5 / hz
    assert stats["errors"] >= 1 and stats["holds"] >= 1
    assert assert_no_stale_action(executed, sources, rec, meta, meta["n_action_steps"]) > 0
