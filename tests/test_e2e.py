"""End to end: the client and ActionChunker against real ``uvicorn server.app:app`` subprocesses on 127.0.0.1
(HTTP and Zenoh on one server), serving the tiny model trained in this test session (``tiny_bundle``).

What each test exercises is said in its docstring. The "slow server" is the real server behind a small
delaying TCP proxy written here (every byte from the server to the client is held back ``delay`` seconds).
No timed asserts: periods are checked structurally (``act`` never blocked more than 1.5 periods; ticks counted).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from client import (
    ActionChunker,
    LatencyStats,
    PolicyClient,
    PolicyRejected,
    PolicyTimeout,
    PolicyUnavailable,
    ZenohPolicyClient,
    wire,
)

REPO = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


from devkit.delay_proxy import DelayProxy  # noqa: E402
from server.launch import LocalServer  # noqa: E402


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def models_dir(tiny_bundle) -> Path:
    return Path(tiny_bundle).parent.parent


@pytest.fixture(scope="module")
def meta(tiny_bundle) -> dict:
    return json.loads((Path(tiny_bundle) / "model.json").read_text())


@pytest.fixture(scope="module")
def server(models_dir, tmp_path_factory):
    s = LocalServer(models_dir, tmp_path_factory.mktemp("server")).start()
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


class LoopThreadCalls:
    """Wraps a client: counts its predicts made on the thread that wrapped it, the control loop's. ``warmup`` makes
    one there per episode; ``act`` must make none (its requests go to the chunker's own thread), which is what
    keeps the loop from ever waiting on the network."""

    def __init__(self, policy):
        self.policy, self.loop_thread, self.on_loop = policy, threading.get_ident(), 0

    def predict(self, obs, **kw):
        self.on_loop += threading.get_ident() == self.loop_thread
        return self.policy.predict(obs, **kw)

    def __getattr__(self, name):
        return getattr(self.policy, name)


def paced_loop(chunker: ActionChunker, meta: dict, ticks: int):
    """A robot loop at chunker.control_hz of wall time on synthetic tick-encoded observations."""
    period = chunker.period_s
    executed, sources = [], []
    nxt = time.perf_counter()
    for t in range(ticks):
        a = chunker.act(make_obs(meta, t, stacked=False))
        executed.append(a)
        sources.append(chunker.last_step.source)
        nxt += period
        time.sleep(max(0.0, nxt - time.perf_counter()))
        nxt = max(nxt, time.perf_counter() - period)  # an overrun restarts the schedule (no catch-up burst)
    return executed, sources


def assert_no_stale_action(executed, sources, rec: Recorder, meta: dict, n_action_steps: int):
    """Every action served from a chunk equals the row of a chunk predicted *for that tick*."""
    offset = meta["n_obs_steps"] - 1
    checked = 0
    for t, (a, src) in enumerate(zip(executed, sources)):
        if src != "chunk":
            continue
        ok = any(
            0 <= t - k < n_action_steps and np.allclose(a, chunk[offset + t - k], atol=1e-6) for k, chunk in rec.chunks
        )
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
    with PolicyClient(server.url, timeout_s=10) as c:  # default model: POST /v1/predict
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
        err = error_from_body(
            r.status, wire.unpackb(r.read()) if "msgpack" in r.getheader("content-type") else json.loads(r.read())
        )
        assert r.status == status and isinstance(err, PolicyRejected) and err.code
    conn.close()


@pytest.fixture(scope="module")
def strict_server(models_dir, tmp_path_factory):
    """API key set, 4 KiB body limit, queue of 1 whose batches gather 300 ms, 1 ms request deadline:
    every valid request is queued past its deadline (504); a second one meanwhile finds the queue full (503)."""
    s = LocalServer(
        models_dir,
        tmp_path_factory.mktemp("strict"),
        zenoh=False,
        env={
            "DPAG_API_KEY": "s3cret",
            "DPAG_MAX_BODY_BYTES": "4096",
            "DPAG_QUEUE_CAPACITY": "1",
            "DPAG_MAX_QUEUE_DELAY_MS": "300",
            "DPAG_REQUEST_TIMEOUT_MS": "1",
        },
    ).start()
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
        c.predict(obs)  # queued 300 ms > its 1 ms deadline: never computed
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
    return ZenohPolicyClient(
        kw.pop("model", meta["name"]),
        connect=[f"tcp/127.0.0.1:{kw.pop('port', server.zenoh_port)}"],
        timeout_s=kw.pop("timeout_s", 10),
        **kw,
    )


def test_zenoh_query_and_stream_against_the_real_server(server, meta):
    """Real server over Zenoh: queryable and robot stream, typed error replies, /metrics counts zenoh."""
    before = server.requests_total("zenoh", "200")
    with zenoh_client(server, meta) as c:
        a = c.predict(make_obs(meta), seed=5)
        assert a.shape == (meta["horizon"], meta["action_dim"])
        with PolicyClient(server.url, model=meta["name"], timeout_s=10) as h:
            assert np.array_equal(a, h.predict(make_obs(meta), seed=5))  # same seed, same chunk on both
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
    return ActionChunker(
        policy,
        meta["n_action_steps"],
        hz,
        n_obs_steps=meta["n_obs_steps"],
        hold_action=np.zeros(meta["action_dim"]),
        **kw,
    )


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_slow_server_loop_keeps_its_period_and_executes_no_stale_action(server, meta, transport):
    """The real server behind a proxy delaying every answer by 2.5 ticks (more than a tick, less than a chunk):
    act() never calls the server from the 10 Hz loop, stale actions are dropped, none is executed."""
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
        watch = LoopThreadCalls(rec)
        ch = chunker_for(watch, meta, hz, prefetch_ticks=meta["n_action_steps"] - 1)
        ch.warmup(make_obs(meta, 0, stacked=False))
        executed, sources = paced_loop(ch, meta, 30)
        s = ch.stats()
        ch.close()
        client.close()
    finally:
        proxy.close()
    assert watch.on_loop == 1  # the warmup: act() never called the server from the loop
    assert s["chunks_received"] >= 3 and s["errors"] == 0
    assert s["actions_dropped_stale"] > 0  # answers came ticks after their observation...
    assert assert_no_stale_action(executed, sources, rec, meta, meta["n_action_steps"]) > 0  # ...none ran late
    assert min(rt for rt in client.stats.values("round_trip_ms")) >= delay * 1e3


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_server_killed_mid_episode_holds_then_resumes_with_fresh_chunks(models_dir, meta, tmp_path, transport):
    """SIGKILL the real server 1 s into a 10 Hz closed-loop episode (sim_robot.rollout.run_wall_episode), keep it down
    until the chunker has held the last target for ``held_ticks`` ticks, then restart it on the same port(s): act()
    never calls the server from the loop, any reported error is typed, and the episode goes on with fresh chunks from
    the new server process and completes. The outage is decided by the chunker's state, not by how fast the
    server boots, so the test cannot pass or fail by timing."""
    from sim_robot.rollout import run_wall_episode

    srv = LocalServer(models_dir, tmp_path, zenoh=transport == "zenoh").start().wait_ready()
    env = episode_env(meta, time_limit=20.0)
    if transport == "http":
        client = PolicyClient(srv.url, model=meta["name"], timeout_s=2, max_retries=2)
    else:
        client = zenoh_client(srv, meta, timeout_s=2)
    watch = LoopThreadCalls(client)
    ch = ActionChunker(watch, meta["n_action_steps"], env.control_hz, n_obs_steps=meta["n_obs_steps"])
    errors: list = []
    kill_tick, held_ticks = 10, 5
    outage = {"holds": 0, "restart_tick": None}

    def on_tick(k, ep, chunker):
        if k == kill_tick:
            srv.kill()
        if k > kill_tick and chunker.last_error is not None:
            errors.append(chunker.last_error)
        if k > kill_tick and outage["restart_tick"] is None:
            outage["holds"] += chunker.last_step.source == "hold"
            if outage["holds"] >= held_ticks:
                srv.start()  # boots while the episode goes on
                outage["restart_tick"] = k

    try:
        res = run_wall_episode(env, ch, seed=0, on_tick=on_tick)
        answered_after_restart = srv.requests_total(transport, "200")
    finally:
        ch.close()
        client.close()
        srv.stop()
    src = res.sources
    assert res.ticks == 200 and "avg_jerk" in res.metrics  # the episode completed
    restart = outage["restart_tick"]
    assert restart is not None, f"the chunker never held while the server was down: {src}"
    assert src[kill_tick + 1 : restart + 1].count("hold") == held_ticks
    assert "chunk" not in src[src.index("hold", kill_tick) : restart + 1]  # no chunk while no server existed
    assert src[restart:].count("chunk") >= 10, f"too few fresh ticks after the restart: {src}\n{srv.log()}"
    assert answered_after_restart >= 1  # ...from the restarted process
    # a request in flight at the restart may be answered by the new process, so an error need not surface
    assert all(isinstance(e, (PolicyUnavailable, PolicyTimeout)) for e in errors), errors
    assert watch.on_loop == 1  # the warmup: through the outage act() never called the server from the loop


# ---------------------------------------------------------------------------------------------- closed-loop episodes
class ReachEnv:
    """The 2-D reaching task the session's tiny model is trained on (tests/conftest.write_reaching_zarr), as a
    closed-loop env with the sim_robot API: the point moves to the commanded target each tick. Episodes run to
    their time limit; success = the point came within 0.05 of the goal; metrics from sim_robot.metrics."""

    action_dim = 2

    def __init__(self, control_hz: float = 10.0, time_limit: float = 3.0):
        self.control_hz, self.time_limit = control_hz, time_limit

    @property
    def obs_spec(self):
        return {k: {"shape": [2], "dtype": "float32", "image": False} for k in ("agent_pos", "goal")}

    def _obs(self):
        return {"agent_pos": self.pos.astype(np.float32), "goal": self.goal.astype(np.float32)}

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.pos, self.goal = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        self.t, self.log, self.t_success = 0.0, [self.pos.copy()], None
        return self._obs(), {}

    def step(self, action):
        from sim_robot.metrics import episode_metrics

        a = np.asarray(action, dtype=np.float64)
        assert a.shape == (2,) and np.all(np.isfinite(a))
        self.pos = np.clip(a, -1.5, 1.5)
        self.log.append(self.pos.copy())
        self.t += 1.0 / self.control_hz
        if self.t_success is None and np.linalg.norm(self.pos - self.goal) < 0.05:
            self.t_success = self.t
        truncated = self.t >= self.time_limit - 1e-9
        info = {}
        if truncated:
            info["metrics"] = episode_metrics(
                np.array(self.log), 1.0 / self.control_hz, self.t_success is not None, self.t_success, self.t
            )
        return self._obs(), 0.0, False, truncated, info


def episode_env(meta: dict, time_limit: float) -> ReachEnv:
    """The reaching env the session's tiny model was trained for."""
    env = ReachEnv(time_limit=time_limit)
    assert env.obs_spec == meta["obs_spec"], f"the tiny model's spec {meta['obs_spec']} is not the reaching task's"
    return env


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_closed_loop_episodes_complete_with_metrics_and_latency(server, meta, transport):
    """sim_robot.run's wall-clock loop (run_wall_episode) with the trained tiny model over each transport:
    episodes complete, metrics and client latency statistics are filled, the server's /metrics counted them."""
    from sim_robot.rollout import run_wall_episode
    from sim_robot.run import episode_row, format_rows

    env = episode_env(meta, time_limit=2.5)
    client = (
        PolicyClient(server.url, model=meta["name"], timeout_s=10)
        if transport == "http"
        else zenoh_client(server, meta)
    )
    watch = LoopThreadCalls(client)
    ch = ActionChunker(watch, meta["n_action_steps"], env.control_hz, n_obs_steps=meta["n_obs_steps"])
    before = server.requests_total(transport, "200")
    total = LatencyStats(10_000)
    try:
        results = [run_wall_episode(env, ch, seed=i, latency=total, policy_stats=client.stats) for i in range(2)]
    finally:
        ch.close()
        client.close()
    rows = [episode_row(i, i, r.metrics, r) for i, r in enumerate(results)]
    print(format_rows(rows))
    for r in results:
        assert r.ticks == round(2.5 * env.control_hz)
        assert set(r.metrics) >= {"success", "avg_jerk", "time_to_complete"} and np.isfinite(r.metrics["avg_jerk"])
        assert r.latency["round_trip_ms"]["n"] >= 1 and r.latency["inference_ms"]["n"] >= 1
        assert r.chunker["fresh_fraction"] > 0
    assert watch.on_loop == len(results)  # one warmup per episode; act() never called the server from the loop
    answered = server.requests_total(transport, "200") - before
    sent = sum(r.chunker["requests"] for r in results)
    assert total.count <= answered <= sent  # every chunk the client got was counted by the server


def test_sim_robot_run_cli_refuses_a_model_that_does_not_fit_the_task(server, meta):
    """`python -m sim_robot.run` names the spec mismatch (the reaching model on a UR5 task) and exits 1."""
    task = "candy_push"
    out = subprocess.run(
        [sys.executable, "-m", "sim_robot.run", "--server", server.url, "--task", task, "--episodes", "1"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1 and "do not fit" in out.stderr and "obs" in out.stderr, out.stderr[-2000:]


@pytest.fixture(scope="module")
def ur5_server(ur5_bundle, tmp_path_factory):
    """A server for the tiny DP-AG trained in this session on UR5 candy_push demos (conftest.ur5_bundle)."""
    s = LocalServer(ur5_bundle.parent.parent, tmp_path_factory.mktemp("ur5srv")).start()
    try:
        yield s.wait_ready()
    finally:
        s.stop()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_sim_robot_run_cli_drives_ur5_episodes_through_the_real_server(ur5_server, transport, tmp_path):
    """`python -m sim_robot.run` on the UR5 candy_push task against the real server: the CLI, MuJoCo env, chunker,
    client and server together (random-weight bundle: this checks the plumbing and the table, not success)."""

    before = ur5_server.requests_total(transport, "200")
    video = tmp_path / "out.mp4"
    args = [
        sys.executable,
        "-m",
        "sim_robot.run",
        "--server",
        ur5_server.url,
        "--task",
        "candy_push",
        "--episodes",
        "2",
        "--time-limit",
        "1.5",
        "--transport",
        transport,
        "--zenoh-connect",
        f"tcp/127.0.0.1:{ur5_server.zenoh_port}",
    ]
    if transport == "http":
        args += ["--render", str(video)]
    out = subprocess.run(
        args, cwd=REPO, capture_output=True, text=True, timeout=180, env={**os.environ, "MUJOCO_GL": "egl"}
    )
    print(out.stdout)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = out.stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:2] == ["episode", "seed"])
    cols = lines[header].split()
    rows = [dict(zip(cols, line.split())) for line in lines[header + 1 : header + 3]]
    assert [r["episode"] for r in rows] == ["0", "1"] and all(r["ticks"] == "15" for r in rows)
    assert all(float(r["avg_jerk"]) > 0 and float(r["rtt_p50_ms"]) > 0 and r["infer_p99_ms"] != "-" for r in rows)
    assert any(line.startswith("summary: success_rate_%") for line in lines)
    assert any(line.startswith("round_trip") for line in lines)
    assert ur5_server.requests_total(transport, "200") - before >= 2
    if transport == "http":
        assert video.stat().st_size > 0
