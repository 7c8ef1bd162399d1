"""Real-time chunking: the server inpaints ``prefix_actions`` on every transport, reproducibly and batched with
plain requests, refuses bad prefixes by name, and agrees with the torch sampler; the chunker uses it, falls back
and refuses a model change."""

from __future__ import annotations

import re
import threading

import httpx
import numpy as np
import pytest
import torch
from test_server_http import metric

from client import ActionChunker, ModelChanged, PolicyClient, PolicyRejected, ZenohPolicyClient, wire
from client.protocol import prefix_rows, rows_from_newest
from devkit.server_harness import ServerThread, free_port, zenoh_config
from devkit.servers import request_obs
from server.bundle import read_bundle
from server.config import Settings
from server.runtime import OrtPolicy
from server.sampler import draw_noise
from training.export import example_obs

MP = {"content-type": "application/msgpack"}


@pytest.fixture(scope="module")
def source_bundle(tiny_bundle):
    """The exported U-Net bundle: its rows mix in time, so the rows after a prefix depend on it (the hand-built
    linear bundle of the other server tests treats each row alone)."""
    return tiny_bundle


@pytest.fixture()
def bundle(models_dir):
    name = next(p for p in models_dir.iterdir()).name
    return read_bundle(next((models_dir / name).iterdir()))


def settings(models_dir, **kw) -> Settings:
    return Settings(
        models_dir=models_dir, ort_intra_threads=1, log_level="warning", **{"max_queue_delay_ms": 0.0, **kw}
    )


def post(url: str, body: dict, fmt: str = "msgpack") -> httpx.Response:
    if fmt == "json":
        return httpx.post(url + "/v1/predict", json=body, timeout=30)
    return httpx.post(url + "/v1/predict", content=wire.packb(body), headers=MP, timeout=30)


def a_prefix(bundle, d: int, seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (d, bundle.action_dim)).astype(np.float32)


def test_prefix_rows_equal_the_prefix_and_d0_is_the_plain_request(models_dir, bundle):
    obs = request_obs(bundle, 2)
    rows = prefix_rows(bundle.n_obs_steps, 3)
    with ServerThread(settings(models_dir)) as srv:
        plain = post(srv.url, {"obs": obs, "seed": 9})
        assert plain.status_code == 200 and "prefix_len" not in wire.unpackb(plain.content)
        plain = wire.unpackb(plain.content)["actions"]
        empty = wire.unpackb(
            post(
                srv.url, {"obs": obs, "seed": 9, "prefix_actions": np.zeros((0, bundle.action_dim), np.float32)}
            ).content
        )
        assert empty["prefix_len"] == 0 and np.array_equal(empty["actions"], plain)  # bit for bit
        prefix = a_prefix(bundle, 3)
        for fmt in ("msgpack", "json"):
            body = {
                "obs": {k: v.tolist() for k, v in obs.items()} if fmt == "json" else obs,
                "seed": 9,
                "prefix_actions": prefix.tolist() if fmt == "json" else prefix,
            }
            r = post(srv.url, body, fmt)
            assert r.status_code == 200, r.text
            reply = wire.unpackb(r.content) if fmt == "msgpack" else r.json()
            got = np.asarray(reply["actions"], np.float32)
            assert reply["prefix_len"] == 3
            assert np.array_equal(got[rows], prefix)  # exactly, in the robot's units
            assert not np.allclose(got[rows.stop :], plain[rows.stop :], atol=1e-6)  # the rest is conditioned on it
        again = wire.unpackb(post(srv.url, {"obs": obs, "seed": 9, "prefix_actions": prefix}).content)["actions"]
        assert np.array_equal(again, got)  # reproducible from the seed


def test_inpainted_and_plain_requests_batch_together_with_solo_answers(models_dir, bundle):
    obs = request_obs(bundle, 5)
    pol = OrtPolicy(bundle, intra_op_threads=1)
    steps = bundle.default_steps
    bodies = [
        {"obs": obs, "seed": 100 + i, **({"prefix_actions": a_prefix(bundle, 1 + i % 4, i)} if i % 2 else {})}
        for i in range(8)
    ]
    solo = [
        pol.predict(
            {k: v[None] for k, v in obs.items()}, pol.noise([b["seed"]], steps), steps, [b.get("prefix_actions")]
        )[0]
        for b in bodies
    ]
    with ServerThread(settings(models_dir, max_queue_delay_ms=200.0, max_batch_size=8)) as srv:
        barrier = threading.Barrier(len(bodies))
        out = [None] * len(bodies)

        def go(i):
            barrier.wait()
            out[i] = wire.unpackb(post(srv.url, bodies[i]).content)

        threads = [threading.Thread(target=go, args=(i,)) for i in range(len(bodies))]
        [t.start() for t in threads]
        [t.join(60) for t in threads]
        text = httpx.get(srv.url + "/metrics").text
    assert metric(text, "dpag_batch_size_bucket", model=bundle.name, le="1.0") < metric(
        text, "dpag_batch_size_count", model=bundle.name
    ), "no batch of more than one request was formed"
    for b, o, want in zip(bodies, out, solo):  # onnxruntime may round differently per batch size
        np.testing.assert_allclose(o["actions"], want, atol=1e-4)
        if "prefix_actions" in b:
            assert np.array_equal(
                o["actions"][prefix_rows(bundle.n_obs_steps, len(b["prefix_actions"]))], b["prefix_actions"]
            )


@pytest.mark.parametrize(
    "prefix, match",
    [
        (np.zeros((2, 7), np.float32), r"expected shape \(d, \d\)"),
        (np.zeros(3, np.float32), r"expected shape \(d, \d\)"),
        ("over", "with 0 <= d <= "),
        (np.array([[np.nan, 0.0]], np.float32), "non-finite"),
        ("big", "non-finite"),
        ([[1, "a"]], "not a rectangular array of numbers|expected a float array"),
        ("huge", "normalises to"),
    ],
    ids=["width", "1-d", "d-over-limit", "nan", "beyond-float32", "strings", "overflowing"],
)
def test_bad_prefixes_are_422s_naming_the_field(models_dir, bundle, prefix, match):
    a = bundle.action_dim
    limit = rows_from_newest(bundle.horizon, bundle.n_obs_steps)
    prefix = (
        {
            "over": np.zeros((limit + 1, a), np.float32),
            "big": np.full((1, a), 1e300),
            "huge": np.full((1, a), 1e30, np.float32),
        }.get(prefix, prefix)
        if isinstance(prefix, str)
        else prefix
    )
    if isinstance(prefix, np.ndarray) and prefix.ndim == 2 and prefix.shape[1] == 2 and a != 2:
        prefix = np.full((1, a), np.nan, np.float32)
    with ServerThread(settings(models_dir)) as srv:
        r = post(srv.url, {"obs": request_obs(bundle), "prefix_actions": prefix})
        assert r.status_code == 422, r.content
        err = wire.unpackb(r.content)["error"]
        assert err["code"] == "invalid_request" and err["detail"]["key"] == "prefix_actions"
        assert re.search(match, err["message"]), err["message"]
        assert httpx.get(srv.url + "/readyz").status_code == 200


def test_server_inpainting_matches_the_torch_sampler(tiny_bundle, tiny_torch_policy):
    policy = tiny_torch_policy
    cfg = policy.cfg
    obs = {k: v[0] for k, v in example_obs(policy, 1, seed=3).items()}
    ort = OrtPolicy(tiny_bundle, intra_op_threads=1)
    prefix = np.random.default_rng(0).uniform(-0.3, 0.3, (4, cfg.action_dim)).astype(np.float32)
    known, mask = ort.inpainting([prefix])
    for steps in (cfg.num_train_timesteps, 10):
        noise = draw_noise(5, cfg.horizon, cfg.action_dim, steps, cfg.num_train_timesteps)[None]
        served = ort.predict({k: v[None] for k, v in obs.items()}, noise, steps, [prefix])[0]
        want = policy.predict_action(
            {k: torch.from_numpy(v)[None] for k, v in obs.items()},
            noise=torch.from_numpy(noise),
            num_steps=steps,
            known=torch.from_numpy(known),
            mask=torch.from_numpy(mask),
        )[0].numpy()
        scale = policy.action_normalizer.action_scale.numpy()
        assert np.abs((served - want) * scale).max() <= 1e-4  # normalised units, as export checks
        assert np.abs((want[prefix_rows(cfg.n_obs_steps, 4)] - prefix) * scale).max() <= 1e-5


def test_prefix_over_both_clients_and_zenoh_streaming(models_dir, bundle, tmp_path):
    port = free_port()
    obs = request_obs(bundle, 1)
    prefix = a_prefix(bundle, 2)
    rows = prefix_rows(bundle.n_obs_steps, 2)
    s = settings(
        models_dir,
        zenoh=True,
        zenoh_prefix="rtctest",
        zenoh_config=zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{port}"]),
    )
    with ServerThread(s) as srv:
        http = PolicyClient(srv.url, timeout_s=30)
        assert np.array_equal(http.predict(obs, seed=1, prefix_actions=prefix)[rows], prefix)
        with pytest.raises(PolicyRejected, match="prefix_actions"):
            http.predict(obs, prefix_actions=np.zeros((1, bundle.action_dim + 1), np.float32))
        for kw in ({"model": bundle.name}, {"robot_id": "r1"}):
            z = ZenohPolicyClient(prefix="rtctest", connect=[f"tcp/127.0.0.1:{port}"], timeout_s=30, **kw)
            try:
                if "model" in kw:  # the info key: the same map as over HTTP, no HTTP needed
                    assert z.info() == httpx.get(f"{srv.url}/v1/models/{bundle.name}").json()
                    typed = z.model_info()
                    assert typed == http.model_info() and typed.name == bundle.name
                    assert typed.n_obs_steps == bundle.n_obs_steps and typed.horizon == bundle.horizon
                    assert {k: list(v.shape) for k, v in typed.obs_spec.items()} == {
                        k: v["shape"] for k, v in bundle.obs_spec.items()
                    }
                got = z.predict(obs, seed=1, prefix_actions=prefix)
                assert np.array_equal(got[rows], prefix) and z.last_response["prefix_len"] == 2
            finally:
                z.close()


# ------------------------------------------------------------------------------------------- the chunker
class RecordingPolicy:
    """Answers chunks whose executed rows are obs_tick*10 + row index; records what each request carried."""

    def __init__(self, horizon=16, n_obs=2, model=("m", "1")):
        self.horizon, self.n_obs, self.model = horizon, n_obs, model
        self.prefixes, self.calls = [], 0
        self.last_response = None
        self.fail = False

    def predict(self, obs, prefix_actions=None):
        self.calls += 1
        if self.fail:
            raise ConnectionError("down")
        self.prefixes.append(prefix_actions)
        t = float(obs["t"][-1, 0])
        a = np.zeros((self.horizon, 1), np.float32)
        a[self.n_obs - 1 :, 0] = 10 * t + np.arange(self.horizon - self.n_obs + 1)
        if prefix_actions is not None:
            a[prefix_rows(self.n_obs, len(prefix_actions))] = prefix_actions
        self.last_response = {"model": self.model[0], "version": self.model[1]}
        return a


def drive(chunker, ticks, start=0):
    out = []
    for t in range(start, start + ticks):
        out.append(chunker.act({"t": np.array([t], np.float32)}))
        chunker.wait_answer(2.0)
    return out


def test_inpainting_chunker_sends_what_it_will_still_execute_and_splices_without_a_jump():
    pol = RecordingPolicy()
    with ActionChunker(pol, n_action_steps=8, control_hz=10, n_obs_steps=2, inpaint=True) as ch:
        ch.warmup({"t": np.array([0], np.float32)})
        actions = drive(ch, 12)
    sent = [p for p in pol.prefixes if p is not None]
    assert sent, "no prefix was sent"
    # the prefix is the old chunk's actions for the ticks from the request's on: rows 10*0 + (4, ...)
    assert sent[0].shape == (1, 1) and float(sent[0][0, 0]) == 4.0
    # the executed sequence never jumps back: the prefix tick is served by the same value from either chunk
    assert ch.stats()["prefix_rows_sent"] == sum(len(p) for p in sent)
    assert [float(a[0]) for a in actions[:5]] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_prefix_length_follows_the_measured_round_trip():
    pol = RecordingPolicy()
    ch = ActionChunker(pol, n_action_steps=8, control_hz=10, n_obs_steps=2, inpaint=True)
    ch.warmup({"t": np.array([0], np.float32)})
    ch._rtts.extend([0.05, 0.25])  # slowest recent trip: 2.5 periods -> 3 ticks
    assert ch.prefix_len(0) == 3
    ch._rtts.extend([2.0] * 8)  # bounded by n_action_steps - 1
    assert ch.prefix_len(0) == 7
    assert ch.prefix_len(6) == 2  # and by what the chunk still covers
    fixed = ActionChunker(pol, n_action_steps=8, control_hz=10, n_obs_steps=2, inpaint=True, prefix_ticks=2)
    fixed.warmup({"t": np.array([0], np.float32)})
    assert fixed.prefix_len(0) == 2  # a robot that knows its latency fixes d
    with pytest.raises(ValueError, match="alternatives"):
        ActionChunker(pol, n_action_steps=8, control_hz=10, inpaint=True, ensemble_m=0.01)


def test_weighted_average_blends_old_and_new_chunk_like_lerobot():
    pol = RecordingPolicy()
    with ActionChunker(pol, n_action_steps=8, control_hz=10, n_obs_steps=2, blend_new=0.7) as ch:
        ch.warmup({"t": np.array([0], np.float32)})
        out = drive(ch, 6)
    # the request at tick 4 answers 40 + i for tick 4 + i; from tick 5 both chunks cover: 0.3 old + 0.7 new
    assert float(out[5][0]) == pytest.approx(0.3 * 5 + 0.7 * 41)
    with pytest.raises(ValueError, match="alternative"):
        ActionChunker(pol, n_action_steps=8, control_hz=10, blend_new=0.7, ensemble_m=0.01)


@pytest.mark.parametrize("fallback, want", [("hold", 3.0), ("zero", 0.0)])
def test_fallback_modes_when_the_server_is_gone(fallback, want):
    pol = RecordingPolicy()
    with ActionChunker(
        pol,
        n_action_steps=4,
        control_hz=10,
        n_obs_steps=2,
        prefetch_ticks=0,
        fallback=fallback,
        retry_backoff_s=(0.01, 0.01),
    ) as ch:
        ch.warmup({"t": np.array([0], np.float32)})
        pol.fail = True
        out = drive(ch, 7)
    assert [float(a[0]) for a in out[:4]] == [0.0, 1.0, 2.0, 3.0]
    assert all(float(a[0]) == want for a in out[4:]) and ch.last_step.source == fallback
    assert ch.stats()["hold_fraction"] == pytest.approx(3 / 7)
    with pytest.raises(ValueError, match="fallback"):
        ActionChunker(pol, n_action_steps=4, control_hz=10, fallback="drift")


def test_a_chunk_from_another_model_is_refused_until_reset():
    pol = RecordingPolicy()
    with ActionChunker(
        pol, n_action_steps=4, control_hz=10, n_obs_steps=2, prefetch_ticks=1, retry_backoff_s=(0.01, 0.01)
    ) as ch:
        ch.warmup({"t": np.array([0], np.float32)})
        pol.model = ("m", "2")  # a reload swapped the version under the episode
        out = drive(ch, 8)
        assert isinstance(ch.last_error, ModelChanged) and ch.last_error.code == "model_changed"
        assert ch.stats()["model_changes_refused"] >= 1
        assert [float(a[0]) for a in out] == [0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0]  # held, never executed
        ch.reset()
        ch.warmup({"t": np.array([20], np.float32)})
        assert float(ch.act({"t": np.array([20], np.float32)})[0]) == 200.0  # the new episode takes version 2


class CountingEnv:
    """obs t = tick; ends after ``n`` steps; records the actions it was given."""

    def __init__(self, n=20):
        self.n, self.actions = n, []

    def reset(self, seed=None):
        self.t, self.actions = 0, []
        return {"t": np.array([0.0], np.float32)}, {}

    def step(self, action):
        self.actions.append(float(action[0]))
        self.t += 1
        done = self.t >= self.n
        return {"t": np.array([self.t], np.float32)}, 0.0, done, False, {"metrics": {"success": True}}


@pytest.mark.parametrize("d", [0, 2])
def test_delayed_episode_serves_each_chunk_from_tick_k_plus_1_plus_d(d):
    from sim_robot.rollout import TickDelayedPolicy, run_delayed_episode

    pol = RecordingPolicy()
    delayed = TickDelayedPolicy(pol, d)
    env = CountingEnv()
    with ActionChunker(delayed, n_action_steps=8, control_hz=10, n_obs_steps=2, max_wait_s=0.0) as ch:
        for _ in range(2):  # a second episode starts clean (no call held over from the first)
            out = run_delayed_episode(env, ch, delayed, seed=0)
    assert out["chunker"]["hold_ticks"] == 0
    # warm-up chunk for ticks 0..7; the request of tick 4 (obs t=4) answers 40 + i for tick 4 + i, usable from 5 + d
    first_new = 5 + d
    assert env.actions[:first_new] == [float(t) for t in range(first_new)]
    assert env.actions[first_new] == 40.0 + 1 + d


@pytest.mark.parametrize(
    "bundle_fixture, run_fixture", [("student_bundle", "tiny_student"), ("progressive_bundle", "progressive_student")]
)
def test_a_distilled_student_inpaints_as_the_ddim_sampler_does(request, bundle_fixture, run_fixture):
    """The consistency and progressive samplers condition on a prefix as DDIM does: before every network call the
    prefix rows of x_t are the prefix noised to that timestep with the request's x_T noise, and the answer's rows
    are the prefix."""
    from training.export import load_policy

    b = read_bundle(request.getfixturevalue(bundle_fixture))
    pol = OrtPolicy(b, intra_op_threads=1)
    policy = load_policy(request.getfixturevalue(run_fixture))[0]
    obs = example_obs(policy, 1, seed=3)
    prefix = a_prefix(b, 3)
    rows = prefix_rows(b.n_obs_steps, 3)
    scale = policy.action_normalizer.action_scale.numpy()
    for steps in (1, 2, 4):
        noise = pol.noise([7], steps)
        plain = pol.predict(obs, noise, steps)
        assert np.array_equal(pol.predict(obs, noise, steps, [np.zeros((0, b.action_dim), np.float32)]), plain)
        got = pol.predict(obs, noise, steps, [prefix])[0]
        assert np.array_equal(got[rows], prefix)
        assert not np.allclose(got[rows.stop :], plain[0][rows.stop :], atol=1e-6)
        known, mask = pol.inpainting([prefix])
        want = policy.predict_action(
            {k: torch.from_numpy(v) for k, v in obs.items()},
            noise=torch.from_numpy(noise),
            num_steps=steps,
            known=torch.from_numpy(known),
            mask=torch.from_numpy(mask),
        )[0].numpy()
        assert np.abs((got - want) * scale).max() <= 1e-4, steps
    obs4 = example_obs(policy, 4, seed=5)
    seeds, prefixes = [10, 11, 12, 13], [None, prefix[:1], None, prefix]
    batch = pol.predict(obs4, pol.noise(seeds, 2), 2, prefixes)
    for i, (seed, p) in enumerate(zip(seeds, prefixes)):
        solo = pol.predict({k: v[i : i + 1] for k, v in obs4.items()}, pol.noise([seed], 2), 2, [p])[0]
        np.testing.assert_allclose(batch[i], solo, atol=1e-4)
        if p is not None:
            assert np.array_equal(batch[i][prefix_rows(b.n_obs_steps, len(p))], p)
