"""Property-based fuzzing of every predict entry point, and Triton-style exact counts.

Random maps, arrays of every numeric dtype and shape, strings and numbers go to HTTP predict (msgpack and
JSON), the Zenoh queryable and the Zenoh streaming key. Whatever comes in: no 5xx, every error body has the
DESIGN.md §4 shape, every Zenoh query and every streamed observation gets exactly one answer, and the server
is still ready and still answers a valid request correctly afterwards. Each fuzz test is bounded in examples
and in time.
"""

from __future__ import annotations

import json
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_server_http import metric, reference

from client import jpeg, wire
from devkit.server_harness import ServerThread, free_port, zenoh_config
from devkit.servers import request_obs
from server.bundle import read_bundle
from server.config import Settings

MP = {"content-type": "application/msgpack"}
JPEG_8 = jpeg.encode(np.full((1, 8, 8, 3), 128, np.uint8), 90)["jpeg"][0]
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
SPEC_KEYS = ["agent_pos", "image"]  # the hand-built bundle's keys (devkit/tiny_bundle.py)

dtypes = st.sampled_from(["float32", "float64", "float16", "int8", "int32", "int64", "uint8", "uint16", "bool"])
arrays = dtypes.flatmap(lambda dt: hnp.arrays(dt, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=9)))
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True),
    st.text(max_size=40),
    st.binary(max_size=40),
)
leaves = st.one_of(
    arrays, scalars, st.lists(st.floats(width=32), max_size=8), st.lists(st.lists(st.floats(), max_size=4), max_size=4)
)
obs_maps = st.dictionaries(st.one_of(st.sampled_from(SPEC_KEYS), st.text(max_size=12)), leaves, max_size=4)
# near-valid requests reach the deep checks: the spec's keys, each either the right dtype and shape with any
# values (NaN, inf, huge), the right shape in another dtype, or anything else; the other fields anything
spec_values = {
    "agent_pos": st.one_of(hnp.arrays("float32", (2, 2)), hnp.arrays(dtypes, (2, 2)), leaves),
    "image": st.one_of(
        hnp.arrays("uint8", (2, 8, 8, 3)),
        hnp.arrays(dtypes, (2, 8, 8, 3)),
        leaves,
        # JPEG frames (client.jpeg): random bytes, and a real 8x8 JPEG's header followed by random bytes
        st.fixed_dictionaries(
            {
                "jpeg": st.lists(
                    st.one_of(st.binary(max_size=64), st.binary().map(lambda b: JPEG_8[:200] + b)), max_size=3
                )
            }
        ),
    ),
}
# ids and names long enough that an error echoing them whole would break the 8 KB bound on error bodies
long_texts = st.integers(129, 100_000).flatmap(lambda n: st.sampled_from(["x", "€", "\x00"]).map(lambda c: c * n))
request_ids = st.one_of(st.text(max_size=200), st.integers(), long_texts)
prefixes = st.one_of(hnp.arrays("float32", hnp.array_shapes(min_dims=2, max_dims=2, max_side=10)), leaves)
near_valid = st.fixed_dictionaries(
    {"obs": st.fixed_dictionaries(spec_values)},
    optional={
        "request_id": request_ids,
        "seed": st.integers(-5, 2**65),
        "num_inference_steps": st.integers(-2, 120),
        "obs_timestamp": st.floats(),
        "prefix_actions": prefixes,
    },
)
requests = st.one_of(
    near_valid,
    st.fixed_dictionaries(
        {"obs": st.one_of(obs_maps, leaves)},
        optional={
            "request_id": request_ids,
            "seed": scalars,
            "num_inference_steps": scalars,
            "obs_timestamp": scalars,
            "prefix_actions": leaves,
            "model": st.one_of(scalars, long_texts),
            "extra": scalars,
        },
    ),
    obs_maps,
    leaves,
)


def is_error_body(body) -> bool:
    err = body.get("error") if isinstance(body, dict) else None
    return (
        isinstance(err, dict)
        and isinstance(err.get("code"), str)
        and isinstance(err.get("message"), str)
        and isinstance(err.get("detail"), dict)
        and len(json.dumps(err, default=str)) < 8192
    )


def jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, bytes):
        return v.decode("latin-1")
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [jsonable(x) for x in v]
    return v


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory, source_bundle):
    from devkit.server_harness import copy_bundle

    models = tmp_path_factory.mktemp("fuzz") / "models"
    copy_bundle(source_bundle, models)
    port = free_port()
    cfg = zenoh_config(models.parent / "server.json5", listen=[f"tcp/127.0.0.1:{port}"])
    s = Settings(
        models_dir=models,
        max_queue_delay_ms=0.0,
        ort_intra_threads=1,
        log_level="error",
        zenoh=True,
        zenoh_config=cfg,
        zenoh_prefix="fuzz",
    )
    with ServerThread(s) as srv:
        ccfg = zenoh_config(models.parent / "client.json5", connect=[f"tcp/127.0.0.1:{port}"])
        with zenoh.open(zenoh.Config.from_file(str(ccfg))) as z:
            bundle = read_bundle(next((models / source_bundle.parent.name).iterdir()))
            yield srv, z, bundle


def still_correct(srv, bundle) -> None:
    assert httpx.get(srv.url + "/readyz", timeout=10).status_code == 200
    obs = request_obs(bundle, 1)
    r = httpx.post(srv.url + "/v1/predict", content=wire.packb({"obs": obs, "seed": 3}), headers=MP, timeout=30)
    assert r.status_code == 200
    np.testing.assert_allclose(wire.unpackb(r.content)["actions"], reference(bundle, obs, 3), atol=1e-5)


def test_fuzz_http_predict_msgpack_and_json(fuzz_server):
    srv, _, bundle = fuzz_server
    t_end = time.monotonic() + 60
    client = httpx.Client(base_url=srv.url, timeout=30)

    @FUZZ
    @given(req=requests, fmt=st.sampled_from(["msgpack", "json"]))
    def one(req, fmt):
        if time.monotonic() > t_end:
            return
        if fmt == "msgpack":
            try:
                body = wire.packb(req)
            except (wire.WireError, TypeError, ValueError, OverflowError):
                return  # our own packer refuses it: nothing of this shape can be sent with our codec
            r = client.post("/v1/predict", content=body, headers=MP)
            decoded = wire.unpackb(r.content)
        else:
            r = client.post(
                "/v1/predict", content=json.dumps(jsonable(req)).encode(), headers={"content-type": "application/json"}
            )
            decoded = r.json()
        assert r.status_code < 500, (r.status_code, decoded)
        if r.status_code == 200:
            acts = np.asarray(decoded["actions"], np.float32)
            assert acts.shape == (bundle.horizon, bundle.action_dim) and np.isfinite(acts).all()
        else:
            assert is_error_body(decoded), decoded

    one()
    client.close()
    still_correct(srv, bundle)
    assert 'status="500"' not in httpx.get(srv.url + "/metrics").text


def test_fuzz_zenoh_query_and_stream_answer_every_message_once(fuzz_server):
    srv, z, bundle = fuzz_server
    t_end = time.monotonic() + 60
    key = f"fuzz/models/{bundle.name}/predict"
    replies: list = []
    got = threading.Condition()

    def on_action(sample):
        with got:
            replies.append(wire.unpackb(sample.payload.to_bytes()))
            got.notify_all()

    sub = z.declare_subscriber("fuzz/robots/fz/actions", on_action)
    pub = z.declare_publisher("fuzz/robots/fz/obs")
    time.sleep(0.5)  # the subscriber reaches the server's session

    @FUZZ
    @given(req=requests, raw=st.one_of(st.none(), st.binary(max_size=64)))
    def one(req, raw):
        if time.monotonic() > t_end:
            return
        if raw is not None:
            payload = raw
        else:
            try:
                payload = wire.packb(req)
            except (wire.WireError, TypeError, ValueError, OverflowError):
                return
        answers = list(z.get(key, payload=payload, timeout=10))
        assert len(answers) == 1
        a = answers[0]
        body = wire.unpackb((a.ok or a.err).payload.to_bytes())
        assert a.ok is not None or is_error_body(body)
        if a.err is not None:
            assert body["error"]["detail"]["status"] < 500, body
        with got:
            n = len(replies)
            pub.put(payload)
            assert got.wait_for(lambda: len(replies) == n + 1, 10), "a streamed observation got no answer"
            assert not got.wait_for(lambda: len(replies) > n + 1, 0.02), "more than one answer"
            last = replies[-1]
        assert "actions" in last or (is_error_body(last) and last["error"]["detail"]["status"] < 500), last

    one()
    sub.undeclare()
    pub.undeclare()
    still_correct(srv, bundle)


# --------------------------------------------------------------------------- exact counts (Triton's style)
def counted_server(models_dir, **kw):
    base = dict(models_dir=models_dir, ort_intra_threads=1, log_level="warning", max_batch_size=64)
    return ServerThread(Settings(**{**base, **kw}))


def wait_queued(srv, name: str, n: int) -> None:
    deadline = time.monotonic() + 20
    while len(srv.batcher(name)._q) < n:
        assert time.monotonic() < deadline, "requests did not reach the queue"
        time.sleep(0.005)


@pytest.mark.parametrize("capacity, extra", [(4, 3), (8, 5)])
def test_queue_of_capacity_n_refuses_exactly_the_k_extra_requests(models_dir, capacity, extra):
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    obs = wire.packb({"obs": request_obs(bundle)})
    # a gathering window longer than the test holds every admitted request in the queue
    with (
        counted_server(models_dir, max_queue_delay_ms=3000.0, queue_capacity=capacity) as srv,
        ThreadPoolExecutor(capacity + extra) as ex,
    ):
        admitted = [
            ex.submit(httpx.post, srv.url + "/v1/predict", content=obs, headers=MP, timeout=30) for _ in range(capacity)
        ]
        wait_queued(srv, bundle.name, capacity)
        refused = [
            ex.submit(httpx.post, srv.url + "/v1/predict", content=obs, headers=MP, timeout=30) for _ in range(extra)
        ]
        codes = sorted(f.result().status_code for f in admitted + refused)
        text = httpx.get(srv.url + "/metrics").text
    assert codes == [200] * capacity + [503] * extra
    assert metric(text, "dpag_requests_total", status="503", transport="http") == extra


def test_deadlines_give_exactly_the_expected_504s(models_dir):
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    obs = wire.packb({"obs": request_obs(bundle)})
    late, on_time = 3, 2
    with counted_server(models_dir, max_queue_delay_ms=600.0) as srv, ThreadPoolExecutor(late + on_time) as ex:
        futs = [
            ex.submit(
                httpx.post, srv.url + "/v1/predict", content=obs, timeout=30, headers={**MP, "x-dpag-timeout-ms": "50"}
            )
            for _ in range(late)
        ]
        wait_queued(srv, bundle.name, late)
        futs += [
            ex.submit(httpx.post, srv.url + "/v1/predict", content=obs, headers=MP, timeout=30) for _ in range(on_time)
        ]
        codes = sorted(f.result().status_code for f in futs)
        text = httpx.get(srv.url + "/metrics").text
    assert codes == [200] * on_time + [504] * late
    assert metric(text, "dpag_batch_size_sum", model=bundle.name) == on_time  # the late ones were never computed
    assert math.isclose(metric(text, "dpag_requests_total", status="504", transport="http"), late)
