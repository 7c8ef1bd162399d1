"""The HTTP server (uvicorn in a thread, real sockets): predict, refusals, auth, batching, reload, queue, deadline,
metrics."""

from __future__ import annotations

import json
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import msgpack
import numpy as np
import pytest

from client import wire
from devkit.server_harness import ServerThread, copy_bundle
from devkit.servers import default_bundle_dir, request_obs
from server.bundle import read_bundle
from server.config import DEFAULT_MODELS_DIR, EMBEDDED_DEFAULT_MODEL, Settings
from server.http_transport import predict_target
from server.runtime import OrtPolicy

MP = {"content-type": "application/msgpack"}


def settings(models_dir, **kw) -> Settings:
    base = dict(models_dir=models_dir, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning")
    base.update(kw)
    return Settings(**base)


def post(c: httpx.Client, path: str, obj, headers=MP, **kw) -> httpx.Response:
    return c.post(path, content=wire.packb(obj), headers=headers, **kw)


def reference(bundle, obs: dict, seed: int, steps: int | None = None) -> np.ndarray:
    pol = OrtPolicy(bundle, intra_op_threads=1)
    steps = steps or bundle.default_steps
    return pol.predict({k: v[None] for k, v in obs.items()}, pol.noise([seed], steps), steps)[0]


def metric(text: str, name: str, **labels) -> float:
    total = 0.0
    for line in text.splitlines():
        if not line.startswith(name + "{") and not line.startswith(name + " "):
            continue
        if all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


@pytest.fixture()
def srv(models_dir):
    with ServerThread(settings(models_dir)) as s:
        yield s


@pytest.fixture()
def bundle(models_dir):
    name = next(p for p in models_dir.iterdir()).name
    return read_bundle(next((models_dir / name).iterdir()))


def test_predict_msgpack_and_json_same_seed_same_chunk(srv, bundle):
    obs = request_obs(bundle, 1)
    want = reference(bundle, obs, seed=5)
    with httpx.Client(base_url=srv.url) as c:
        r = post(
            c, f"/v1/models/{bundle.name}/predict", {"obs": obs, "seed": 5, "request_id": "abc", "obs_timestamp": 12.5}
        )
        assert r.status_code == 200 and r.headers["content-type"] == "application/msgpack"
        body = wire.unpackb(r.content)
        a = body["actions"]
        assert a.dtype == np.float32 and a.shape == (bundle.horizon, bundle.action_dim)
        np.testing.assert_allclose(a, want, atol=1e-5)
        assert body["request_id"] == "abc" and body["obs_timestamp"] == 12.5
        assert body["model"] == bundle.name and body["version"] == bundle.version
        assert body["n_action_steps"] == bundle.n_action_steps
        assert set(body["timing"]) == {"queue_ms", "inference_ms", "server_ms"}
        assert body["timing"]["server_ms"] >= body["timing"]["inference_ms"] > 0
        # JSON, default model route, same seed -> the same chunk
        r = c.post("/v1/predict", json={"obs": {k: v.tolist() for k, v in obs.items()}, "seed": 5})
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        np.testing.assert_array_equal(np.asarray(r.json()["actions"], np.float32), a)
        # another seed -> another chunk; no seed -> a fresh one
        other = wire.unpackb(post(c, "/v1/predict", {"obs": obs, "seed": 6}).content)["actions"]
        assert not np.allclose(other, a)
        # explicit steps: DDPM (all train steps) works and differs from the default
        k = bundle.num_train_timesteps
        if bundle.max_steps == k:
            r = post(c, "/v1/predict", {"obs": obs, "seed": 5, "num_inference_steps": k})
            np.testing.assert_allclose(wire.unpackb(r.content)["actions"], reference(bundle, obs, 5, k), atol=1e-5)


def test_predict_target_names_only_the_two_predict_paths():
    assert predict_target("/v1/predict") is None
    assert predict_target("/v1/models/peg/predict") == "peg"
    for path in ("/v1/models//predict", "/v1/models/a/b/predict", "/v1/predictx", "/v1/models/peg", "/predict"):
        assert predict_target(path) is False, path


def test_msgpack_fast_route_and_fastapi_routes_answer_alike(srv, bundle):
    """The msgpack route skips FastAPI; what it answers (chunk, errors, metrics) is the JSON route's answer."""
    obs = request_obs(bundle, 1)
    with httpx.Client(base_url=srv.url) as c:
        fast = post(c, f"/v1/models/{bundle.name}/predict", {"obs": obs, "seed": 3})
        slow = c.post(
            f"/v1/models/{bundle.name}/predict", json={"obs": {k: v.tolist() for k, v in obs.items()}, "seed": 3}
        )
        np.testing.assert_array_equal(
            wire.unpackb(fast.content)["actions"], np.asarray(slow.json()["actions"], np.float32)
        )
        assert fast.headers["x-request-id"] and slow.headers["x-request-id"]
        # the same refusals: unknown model, bad content, a body over the limit
        for how in ("msgpack", "json"):
            send = (lambda p, o: post(c, p, o)) if how == "msgpack" else (lambda p, o: c.post(p, json=o))
            r = send("/v1/models/nope/predict", {"obs": {}})
            assert r.status_code == 404 and r.headers["content-type"] == f"application/{how}", how
            r = send("/v1/predict", {"obs": {"x": [1.0]}})
            assert r.status_code == 422, how
        r = c.post("/v1/predict", content=b"x" * (srv.app.state.settings.max_body_bytes + 1), headers=MP)
        assert r.status_code == 413 and wire.unpackb(r.content)["error"]["code"] == "payload_too_large"
        # a msgpack POST to a path that is not a predict path still gets FastAPI's 404 / 405
        assert post(c, "/v1/models/a/b/predict", {"obs": {}}).status_code == 404
        assert c.get("/v1/predict").status_code == 405
        text = c.get("/metrics").text
    assert metric(text, "dpag_requests_total", transport="http", status="200") >= 2
    assert metric(text, "dpag_requests_total", transport="http", status="404") >= 2


def test_info_routes_and_openapi(srv, bundle):
    with httpx.Client(base_url=srv.url) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        ready = c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["ready"] is True
        models = c.get("/v1/models").json()
        assert [m["name"] for m in models["models"]] == [bundle.name] and models["default_model"] == bundle.name
        info = c.get(f"/v1/models/{bundle.name}").json()
        assert info["obs_spec"] == bundle.obs_spec and "files" not in info
        assert info["request_shapes"] == {k: [bundle.n_obs_steps, *s["shape"]] for k, s in bundle.obs_spec.items()}
        r = c.get("/v1/models/nope")
        assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_model"
        spec = c.get("/openapi.json").json()
        body = spec["paths"]["/v1/models/{name}/predict"]["post"]["requestBody"]
        assert set(body["content"]) == {"application/msgpack", "application/json"}
        assert "__ndarray__" in body["description"]
        assert "application/msgpack" in spec["paths"]["/v1/predict"]["post"]["responses"]["200"]["content"]


def test_the_embedded_models_dir_serves_its_named_default_on_the_bare_path(tmp_path):
    """The embedded dir serves several models; /v1/predict takes EMBEDDED_DEFAULT_MODEL, not the first by name.
    Another dir keeps the first-by-name rule, and DPAG_DEFAULT_MODEL overrides both."""
    assert Settings().default_model == EMBEDDED_DEFAULT_MODEL
    assert Settings(models_dir=tmp_path).default_model is None
    assert Settings.from_env({"DPAG_DEFAULT_MODEL": "candy_push"}).default_model == "candy_push"
    with ServerThread(settings(DEFAULT_MODELS_DIR)) as srv, httpx.Client(base_url=srv.url, timeout=30) as c:
        listing = c.get("/v1/models").json()
        default = read_bundle(default_bundle_dir())
        answer = wire.unpackb(post(c, "/v1/predict", {"obs": request_obs(default), "seed": 3}).content)
    names = sorted(m["name"] for m in listing["models"])
    assert names[0] != EMBEDDED_DEFAULT_MODEL and EMBEDDED_DEFAULT_MODEL in names  # the rule is not "first by name"
    assert listing["default_model"] == EMBEDDED_DEFAULT_MODEL == default.name
    assert answer["model"] == EMBEDDED_DEFAULT_MODEL


def _nd(data: bytes, dtype: str, shape) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def _bad_cases(b):
    """(id, path, body bytes, headers, status, needle) for every class of bad input."""
    name = b.name
    obs = request_obs(b, 0)
    key0 = next(iter(b.obs_spec))
    fkeys = [k for k, s in b.obs_spec.items() if s["dtype"] == "float32"]
    fk = fkeys[0] if fkeys else None
    good_shape = list(obs[key0].shape)
    path = f"/v1/models/{name}/predict"
    js = {"content-type": "application/json"}

    def mp(o):
        return wire.packb(o)

    def with_obs(**changes):
        o = dict(obs)
        o.update(changes)
        return {"obs": o}

    wrong_shape = np.zeros([good_shape[0] + 1, *good_shape[1:]], dtype=obs[key0].dtype)
    cases = [
        ("garbage", path, b"\xc1\xff\x00garbage", MP, 400, "undecodable msgpack"),
        ("truncated", path, mp({"obs": obs})[:-3], MP, 400, "undecodable msgpack"),
        ("empty", path, b"", MP, 400, "empty body"),
        ("json-garbage", path, b"{not json", js, 400, "undecodable JSON"),
        ("json-deep", path, b"[" * 100000 + b"]" * 100000, js, 400, "undecodable JSON"),
        ("msgpack-deep", path, b"\x91" * 5000 + b"\xc0", MP, 400, "nested too deeply"),
        ("ext-type", path, msgpack.packb(msgpack.ExtType(3, b"x")), MP, 400, "ext type"),
        ("bad-ndarray", path, msgpack.packb({"obs": {key0: _nd(b"\0" * 3, "<f4", [1])}}), MP, 400, "needs 4 bytes"),
        ("object-dtype", path, msgpack.packb({"obs": {key0: _nd(b"\0" * 8, "|O", [1])}}), MP, 400, "not allowed"),
        ("too-many-arrays", path, mp({"obs": obs, "junk": [np.zeros(1, np.uint8)] * 100}), MP, 400, "too many arrays"),
        ("text-plain", path, mp({"obs": obs}), {"content-type": "text/plain"}, 415, "not supported"),
        ("no-ctype", path, mp({"obs": obs}), {}, 415, "not supported"),
        ("huge", path, b"\0" * (8 * 1024 * 1024 + 1), MP, 413, "over the limit"),
        ("top-list", path, mp([1, 2]), MP, 422, "must be a map"),
        ("no-obs", path, mp({"seed": 1}), MP, 422, "field 'obs'"),
        ("obs-not-map", path, mp({"obs": [1]}), MP, 422, "field 'obs'"),
        (
            "missing-key",
            path,
            mp({"obs": {k: v for k, v in obs.items() if k != key0}}),
            MP,
            422,
            f"missing key(s) ['{key0}']",
        ),
        ("extra-key", path, mp(with_obs(bogus=np.zeros(2, np.float32))), MP, 422, "unexpected key(s) ['bogus']"),
        (
            "wrong-shape",
            path,
            mp(with_obs(**{key0: wrong_shape})),
            MP,
            422,
            f"obs['{key0}']: expected shape {good_shape}",
        ),
        ("wrong-type", path, mp(with_obs(**{key0: "hello"})), MP, 422, f"obs['{key0}']: expected an array"),
        (
            "unknown-field",
            path,
            mp({"obs": obs, "temperature": 1}),
            MP,
            422,
            "unknown request field(s) ['temperature']",
        ),
        ("seed-str", path, mp({"obs": obs, "seed": "abc"}), MP, 422, "seed must be an integer"),
        ("seed-float", path, mp({"obs": obs, "seed": 1.5}), MP, 422, "seed must be an integer"),
        ("seed-bool", path, mp({"obs": obs, "seed": True}), MP, 422, "seed must be an integer"),
        ("seed-neg", path, mp({"obs": obs, "seed": -1}), MP, 422, "seed must be an integer in [0, 2**64 - 1]"),
        (
            "seed-huge",
            path,
            json.dumps({"obs": {k: v.tolist() for k, v in obs.items()}, "seed": 2**70}).encode(),
            js,
            422,
            "seed must be an integer in",
        ),
        ("steps-0", path, mp({"obs": obs, "num_inference_steps": 0}), MP, 422, f"[1, {b.max_steps}]"),
        ("steps-high", path, mp({"obs": obs, "num_inference_steps": b.max_steps + 1}), MP, 422, f"[1, {b.max_steps}]"),
        ("steps-str", path, mp({"obs": obs, "num_inference_steps": "ten"}), MP, 422, "num_inference_steps must be"),
        ("request-id-int", path, mp({"obs": obs, "request_id": 7}), MP, 422, "request_id must be a string"),
        ("timestamp-str", path, mp({"obs": obs, "obs_timestamp": "now"}), MP, 422, "obs_timestamp must be"),
        (
            "json-ragged",
            path,
            json.dumps({"obs": {**{k: v.tolist() for k, v in obs.items()}, key0: [[1], [1, 2]]}}).encode(),
            js,
            422,
            f"obs['{key0}']: not a rectangular array",
        ),
        (
            "json-strings",
            path,
            json.dumps({"obs": {**{k: v.tolist() for k, v in obs.items()}, key0: [["a"]]}}).encode(),
            js,
            422,
            f"obs['{key0}']: expected numbers",
        ),
        ("unknown-model", "/v1/models/nope/predict", mp({"obs": obs}), MP, 404, "unknown model 'nope'"),
        ("timeout-header", path, mp({"obs": obs}), {**MP, "x-dpag-timeout-ms": "soon"}, 400, "X-DPAG-Timeout-Ms"),
    ]
    if fk is not None:
        nan = obs[fk].copy()
        nan.flat[0] = np.nan
        cases += [
            (
                "wrong-dtype",
                path,
                mp(with_obs(**{fk: obs[fk].astype(np.float64)})),
                MP,
                422,
                f"obs['{fk}']: expected dtype float32, got float64",
            ),
            ("nan", path, mp(with_obs(**{fk: nan})), MP, 422, f"obs['{fk}']: 1 non-finite value(s)"),
            (
                "json-inf",
                path,
                json.dumps(
                    {"obs": {**{k: v.tolist() for k, v in obs.items()}, fk: np.full(obs[fk].shape, 1e39).tolist()}}
                ).encode(),
                js,
                422,
                f"obs['{fk}']",
            ),
        ]
    ukeys = [k for k, s in b.obs_spec.items() if s["dtype"] == "uint8"]
    if ukeys:
        uk = ukeys[0]
        cases += [
            (
                "json-u8-range",
                path,
                json.dumps(
                    {"obs": {**{k: v.tolist() for k, v in obs.items()}, uk: np.full(obs[uk].shape, 300).tolist()}}
                ).encode(),
                js,
                422,
                f"obs['{uk}']: expected integers in [0, 255]",
            ),
            (
                "u8-as-float",
                path,
                mp(with_obs(**{uk: obs[uk].astype(np.float32)})),
                MP,
                422,
                f"obs['{uk}']: expected dtype uint8, got float32",
            ),
        ]
    return cases


def test_every_bad_input_class_is_refused_with_a_named_problem(srv, bundle):
    seen = set()
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        for cid, path, body, headers, status, needle in _bad_cases(bundle):
            r = c.post(path, content=body, headers=headers)
            assert r.status_code == status, (cid, r.status_code, r.text[:300])
            err = (wire.unpackb(r.content) if r.headers["content-type"] == "application/msgpack" else r.json())["error"]
            assert needle in err["message"], (cid, err)
            assert err["code"] and err["detail"]["status"] == status
            seen.add(status)
        # a body announced small but streamed past the limit (chunked) is cut off too
        r = c.post(f"/v1/models/{bundle.name}/predict", content=iter([b"\0" * (1 << 20)] * 9), headers=MP)
        assert r.status_code == 413
        # routes and methods that do not exist answer in the error shape too
        r = c.get("/v2/nothing")
        assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
        r = c.get("/v1/predict")
        assert r.status_code == 405 and "error" in r.json()
        assert seen == {400, 404, 413, 415, 422}
        # still ready and still correct afterwards
        assert c.get("/readyz").status_code == 200
        obs = request_obs(bundle, 3)
        r = post(c, "/v1/predict", {"obs": obs, "seed": 9})
        np.testing.assert_allclose(wire.unpackb(r.content)["actions"], reference(bundle, obs, 9), atol=1e-5)
        text = c.get("/metrics").text
    assert metric(text, "dpag_requests_total", transport="http", status="500") == 0
    assert metric(text, "dpag_requests_total", transport="http", status="422") >= 20


def test_auth_on(models_dir, bundle):
    obs = request_obs(bundle)
    s = settings(models_dir, api_key="k-predict", admin_key="k-admin")
    with ServerThread(s) as srv, httpx.Client(base_url=srv.url) as c:
        for headers, status in [
            ({}, 401),
            ({"authorization": "Bearer nope"}, 401),
            ({"authorization": "Basic k-predict"}, 401),
            ({"authorization": "Bearer k-admin"}, 401),
            ({"authorization": "Bearer k-predict"}, 200),
        ]:
            r = post(c, "/v1/predict", {"obs": obs}, headers={**MP, **headers})
            assert r.status_code == status, headers
            if status == 401:
                assert (
                    r.headers["www-authenticate"] == "Bearer"
                    and wire.unpackb(r.content)["error"]["code"] == "unauthorized"
                )
        assert c.post("/v1/admin/reload").status_code == 401
        assert c.post("/v1/admin/reload", headers={"authorization": "Bearer k-predict"}).status_code == 401
        r = c.post("/v1/admin/reload", headers={"authorization": "Bearer k-admin"})
        assert r.status_code == 200 and r.json()["models"][0]["name"] == bundle.name
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200


def test_auth_off_is_open(srv):
    with httpx.Client(base_url=srv.url) as c:
        assert c.post("/v1/admin/reload").status_code == 200


def test_concurrent_clients_are_batched_and_each_gets_its_unbatched_answer(models_dir, bundle):
    s = settings(models_dir, max_queue_delay_ms=20.0, max_batch_size=8)
    per_client = 4
    jobs = [(i, 1000 + i) for i in range(8 * per_client)]
    obs = {i: request_obs(bundle, i) for i, _ in jobs}
    with ServerThread(s) as srv:
        barrier = threading.Barrier(8)

        def client(ci: int):
            out = {}
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                barrier.wait()
                for i, seed in jobs[ci::8]:
                    r = post(c, "/v1/predict", {"obs": obs[i], "seed": seed})
                    assert r.status_code == 200, r.text
                    out[i] = wire.unpackb(r.content)["actions"]
            return out

        with ThreadPoolExecutor(8) as ex:
            results = {}
            for part in ex.map(client, range(8)):
                results.update(part)
        text = httpx.get(srv.url + "/metrics").text
    assert len(results) == len(jobs)
    for i, seed in jobs:  # batched vs alone: onnxruntime kernels may round differently per batch size
        np.testing.assert_allclose(results[i], reference(bundle, obs[i], seed), atol=1e-4)
    n_batches = metric(text, "dpag_batch_size_count", model=bundle.name)
    n_single = metric(text, "dpag_batch_size_bucket", model=bundle.name, le="1.0")
    assert metric(text, "dpag_batch_size_sum", model=bundle.name) == len(jobs)
    assert n_single < n_batches, "no batch of more than one request was formed"


def test_reload_under_concurrent_load_drops_nothing(models_dir, bundle):
    s = settings(models_dir)
    stop = threading.Event()
    obs = request_obs(bundle, 2)
    want = reference(bundle, obs, 77)
    with ServerThread(s) as srv:

        def hammer():
            seen = []
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                while not stop.is_set() and len(seen) < 2000:
                    r = post(c, "/v1/predict", {"obs": obs, "seed": 77})
                    body = wire.unpackb(r.content)
                    seen.append((r.status_code, body.get("version"), body.get("actions")))
            return seen

        with ThreadPoolExecutor(4) as ex:
            futs = [ex.submit(hammer) for _ in range(4)]
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                for v in ("2", "3", "4"):
                    time.sleep(0.15)
                    copy_bundle(bundle.path, models_dir, version=v)
                    r = c.post("/v1/admin/reload")
                    assert r.status_code == 200 and r.json()["models"][0]["version"] == v
                time.sleep(0.15)
            stop.set()
            seen = [x for f in futs for x in f.result()]
    statuses = {st for st, _, _ in seen}
    assert statuses == {200}, statuses
    versions = {v for _, v, _ in seen}
    assert {bundle.version, "4"} <= versions
    for _, _, a in seen:
        np.testing.assert_allclose(a, want, atol=1e-5)


def _wait_queued(srv, name: str, n: int) -> None:
    deadline = time.monotonic() + 10
    while len(srv.batcher(name)._q) < n:
        assert time.monotonic() < deadline, "requests did not reach the queue"
        time.sleep(0.005)


def test_queue_full_answers_503_with_retry_after(models_dir, bundle):
    # a long gathering window keeps the first requests queued, so the queue state is deterministic
    s = settings(models_dir, max_queue_delay_ms=1500.0, max_batch_size=16, queue_capacity=2)
    obs = request_obs(bundle)
    with ServerThread(s) as srv, ThreadPoolExecutor(2) as ex:
        futs = []
        for i in range(2):
            futs.append(
                ex.submit(
                    lambda i=i: httpx.post(
                        srv.url + "/v1/predict", content=wire.packb({"obs": obs, "seed": i}), headers=MP, timeout=30
                    )
                )
            )
            _wait_queued(srv, bundle.name, i + 1)
        r = httpx.post(srv.url + "/v1/predict", content=wire.packb({"obs": obs}), headers=MP)
        assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1
        err = wire.unpackb(r.content)["error"]
        assert err["code"] == "queue_full" and "full" in err["message"]
        assert [f.result().status_code for f in futs] == [200, 200]
        assert httpx.get(srv.url + "/readyz").status_code == 200


def test_deadline_passed_in_queue_answers_504_not_computed(models_dir, bundle):
    s = settings(models_dir, max_queue_delay_ms=400.0, max_batch_size=16)
    obs = request_obs(bundle)
    with ServerThread(s) as srv, ThreadPoolExecutor(2) as ex:
        late = ex.submit(
            lambda: httpx.post(
                srv.url + "/v1/predict",
                content=wire.packb({"obs": obs, "seed": 1}),
                headers={**MP, "x-dpag-timeout-ms": "50"},
                timeout=30,
            )
        )
        _wait_queued(srv, bundle.name, 1)
        ok = ex.submit(
            lambda: httpx.post(
                srv.url + "/v1/predict", content=wire.packb({"obs": obs, "seed": 2}), headers=MP, timeout=30
            )
        )
        r = late.result()
        assert r.status_code == 504
        assert wire.unpackb(r.content)["error"]["code"] == "deadline_exceeded"
        assert ok.result().status_code == 200
        text = httpx.get(srv.url + "/metrics").text
    # the late request was not computed: the one batch held only the other request
    assert metric(text, "dpag_batch_size_sum", model=bundle.name) == 1
    assert metric(text, "dpag_requests_total", status="504", transport="http") == 1


def test_metrics_after_traffic(srv, bundle):
    with httpx.Client(base_url=srv.url) as c:
        for i in range(3):
            assert post(c, "/v1/predict", {"obs": request_obs(bundle), "seed": i}).status_code == 200
        assert post(c, "/v1/predict", {"obs": {}}).status_code == 422
        r = c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    t = r.text
    m = bundle.name
    assert metric(t, "dpag_requests_total", model=m, transport="http", status="200") == 3
    assert metric(t, "dpag_requests_total", model=m, transport="http", status="422") == 1
    assert metric(t, "dpag_request_duration_seconds_count", model=m, transport="http", status="200") == 3
    assert metric(t, "dpag_queue_wait_seconds_count", model=m, transport="http") == 3
    assert metric(t, "dpag_inference_seconds_count", model=m) == 3
    assert metric(t, "dpag_batch_size_count", model=m) == 3
    for le in ("0.0005", "2.0", "+Inf"):
        assert re.search(rf'dpag_request_duration_seconds_bucket\{{.*le="{re.escape(le)}"', t), le


def test_empty_or_missing_models_dir_starts_not_ready_then_reload_serves(tmp_path, source_bundle):
    empty = tmp_path / "models"
    for d in (tmp_path / "missing", empty):
        if d is empty:
            d.mkdir()
        with ServerThread(settings(d)) as srv, httpx.Client(base_url=srv.url) as c:
            assert c.get("/healthz").status_code == 200
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
            assert c.get("/v1/models").json()["models"] == []
            r = c.post("/v1/predict", json={"obs": {}})
            assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
            if d is empty:
                b = read_bundle(copy_bundle(source_bundle, empty))
                assert c.post("/v1/admin/reload").json()["models"][0]["name"] == b.name
                assert c.get("/readyz").status_code == 200
                assert post(c, "/v1/predict", {"obs": request_obs(b)}).status_code == 200


def test_broken_newer_version_is_reported_and_older_one_served(models_dir, bundle):
    bad = copy_bundle(bundle.path, models_dir, version="9")
    (bad / "noise_pred.onnx").write_bytes(b"tampered")
    with ServerThread(settings(models_dir)) as srv, httpx.Client(base_url=srv.url) as c:
        models = c.get("/v1/models").json()
        assert models["models"][0]["version"] == bundle.version
        assert any("wrong sha256 of noise_pred.onnx" in e for e in models["errors"])
        assert c.get("/readyz").status_code == 200
        r = post(c, "/v1/predict", {"obs": request_obs(bundle)})
        assert r.status_code == 200 and wire.unpackb(r.content)["version"] == bundle.version
