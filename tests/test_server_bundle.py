"""server/sampler.py and server/bundle.py: the sampler contract, bundle refusals and the ORT policy."""

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from devkit.tiny_bundle import make_tiny_bundle, random_obs, reference_cond, reference_eps, tiny_meta, weights
from server import sampler
from server.bundle import BundleError, read_bundle, write_bundle
from server.runtime import OrtPolicy

K = 100


def test_schedule_matches_the_formula():
    ac = sampler.alphas_cumprod(K)
    assert ac.dtype == np.float64 and ac.shape == (K,)

    def abar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    assert ac[0] == pytest.approx(abar(1 / K) / abar(0), rel=1e-12)
    assert ac[K - 1] == pytest.approx(math.prod(1 - min(1 - abar((i + 1) / K) / abar(i / K), 0.999) for i in range(K)))
    assert np.all(np.diff(ac) < 0)


def test_timesteps():
    assert sampler.timesteps(10, K) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert sampler.timesteps(3, K) == [66, 33, 0]
    assert sampler.timesteps(K, K) == list(range(K - 1, -1, -1))
    for bad in (0, K + 1, 2.0, True):
        with pytest.raises(ValueError, match="num_steps"):
            sampler.timesteps(bad, K)


def test_noise_layout_per_seed():
    n = sampler.draw_noise(7, 4, 3, K, K)
    assert n.shape == (K, 4, 3) and n.dtype == np.float32
    rng = np.random.default_rng(7)
    np.testing.assert_array_equal(n[0], rng.standard_normal((4, 3), dtype=np.float32))  # x_T
    np.testing.assert_array_equal(n[1], rng.standard_normal((4, 3), dtype=np.float32))  # z_{K-1}
    d = sampler.draw_noise(7, 4, 3, 10, K)
    assert d.shape == (1, 4, 3)
    np.testing.assert_array_equal(d[0], n[0])


@pytest.mark.parametrize("steps", [1, 5, 10, K])
def test_sampler_recovers_x0_from_a_perfect_denoiser(steps):
    ac = sampler.alphas_cumprod(K)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-0.9, 0.9, (3, 4, 2)).astype(np.float32)

    def oracle(x, t):
        a = ac[t].reshape(-1, 1, 1)
        return ((x - np.sqrt(a) * x0) / np.sqrt(1 - a)).astype(np.float32)

    noise = np.stack([sampler.draw_noise(s, 4, 2, steps, K) for s in range(3)])
    np.testing.assert_allclose(sampler.sample(oracle, noise, steps, ac), x0, atol=2e-5)


def test_ddpm_two_step_by_hand():
    ac = sampler.alphas_cumprod(2)
    x_t, z1 = np.float32([[[0.3]]]), np.float32([[[0.7]]])
    e1, e0 = 0.2, -0.1
    eps = {1: e1, 0: e0}
    out = sampler.sample(lambda x, t: np.full_like(x, eps[int(t[0])]), np.stack([x_t, z1], axis=1), 2, ac)
    a1, a0 = ac[1], ac[0]
    x0 = min(max((0.3 - math.sqrt(1 - a1) * e1) / math.sqrt(a1), -1), 1)
    ca = a1 / a0
    x1 = (math.sqrt(a0) * (1 - ca) / (1 - a1)) * x0 + (math.sqrt(ca) * (1 - a0) / (1 - a1)) * 0.3
    x1 += math.sqrt((1 - a0) / (1 - a1) * (1 - ca)) * 0.7
    want = min(max((x1 - math.sqrt(1 - a0) * e0) / math.sqrt(a0), -1), 1)
    assert out.dtype == np.float32
    assert float(out[0, 0, 0]) == pytest.approx(want, abs=1e-6)


def test_sampler_refuses_wrong_noise_shape():
    with pytest.raises(ValueError, match=r"\(B, 100, horizon"):
        sampler.sample(lambda x, t: x, np.zeros((1, 1, 4, 2), np.float32), K, sampler.alphas_cumprod(K))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return make_tiny_bundle(tmp_path_factory.mktemp("models"))


def test_write_read_round_trip(tiny):
    b = read_bundle(tiny)
    assert {k: v for k, v in b.meta.items() if k not in ("files", "created", "manifest_sha256")} == (
        tiny_meta().to_json()
    )  # what the producer filled in is what is read back
    assert b.name == "tiny" and b.version == "1" and b.horizon == 8
    assert set(b.meta["files"]) == {"obs_encoder.onnx", "noise_pred.onnx"}
    assert all(len(v["sha256"]) == 64 for v in b.meta["files"].values())
    assert "files" not in b.public_info() and b.public_info()["request_shapes"]["image"] == [2, 8, 8, 3]


def test_normalized_answer_is_the_env_answer_in_the_networks_units(tiny):
    """predict(normalized=True) is the sampler's output itself: mapped back through the action normaliser it is
    the env-unit answer (what export's parity check compares against torch without re-scaling)."""
    b = read_bundle(tiny)
    pol = OrtPolicy(b, intra_op_threads=1)
    obs = random_obs(3)
    noise = pol.noise([1, 2, 3], 5)
    env_units = pol.predict(obs, noise, 5)
    normalized = pol.predict(obs, noise, 5, normalized=True)
    scale, offset = b.action_limits
    assert np.abs(normalized).max() <= 1.0 + 1e-6  # the clipped sampler's range
    np.testing.assert_allclose(normalized, env_units * scale + offset, atol=1e-5)
    assert not np.allclose(normalized, env_units)


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def _edit_meta(path, fn):
    mj = path / "model.json"
    meta = json.loads(mj.read_text())
    fn(meta)
    mj.write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "breaker, needle",
    [
        (lambda p: (p / "noise_pred.onnx").write_bytes(b"tampered"), "wrong sha256 of noise_pred.onnx"),
        (lambda p: (p / "obs_encoder.onnx").unlink(), "missing file obs_encoder.onnx"),
        (lambda p: (p / "model.json").unlink(), "missing file model.json"),
        (lambda p: (p / "model.json").write_text("{not json"), "not valid JSON"),
        (lambda p: (p / "extra.bin").write_bytes(b"x"), "not listed (so not verified) in model.json: extra.bin"),
        (lambda p: _edit_meta(p, lambda m: m.update(format_version=2)), "unknown format_version 2"),
        (lambda p: _edit_meta(p, lambda m: m.pop("horizon")), "missing field 'horizon'"),
        (lambda p: _edit_meta(p, lambda m: m["scheduler"].pop("clip_sample")), "missing field scheduler.clip_sample"),
        (lambda p: _edit_meta(p, lambda m: m["scheduler"].update(prediction_type="sample")), "prediction_type"),
        (lambda p: _edit_meta(p, lambda m: m["obs_spec"]["image"].update(dtype="float64")), "obs_spec['image'].dtype"),
        (lambda p: _edit_meta(p, lambda m: m["inference"].update(max_steps=101)), "max_steps (101)"),
        (lambda p: _edit_meta(p, lambda m: m["scheduler"].update(type="euler")), "scheduler.type must be one of"),
        (
            lambda p: _edit_meta(p, lambda m: m["scheduler"].update(type="consistency")),
            "missing field scheduler.timesteps",
        ),
        (
            lambda p: _edit_meta(
                p,
                lambda m: m["scheduler"].update(
                    type="consistency", timesteps=[0, 50, 20], sigma_data=0.5, timestep_scaling=10.0
                ),
            ),
            "ascending non-negative integers",
        ),
        (
            lambda p: _edit_meta(
                p,
                lambda m: m["scheduler"].update(
                    type="consistency", timesteps=[0, 50], sigma_data=0.5, timestep_scaling=10.0
                ),
            ),
            "<= len(scheduler.timesteps) (2)",
        ),
        (
            lambda p: _edit_meta(p, lambda m: m["scheduler"].update(type="progressive", timesteps=[42, 90, 90])),
            "progressive timesteps must be ascending non-negative integers",
        ),
        (
            lambda p: _edit_meta(p, lambda m: m["scheduler"].update(type="progressive", timesteps=[42, 100])),
            "field scheduler.timesteps must lie in [0, 100)",
        ),
        (lambda p: _edit_meta(p, lambda m: m["normalizer"]["action"].update(scale=[1.0])), "normalizer.action.scale"),
        (lambda p: _edit_meta(p, lambda m: m["files"].pop("noise_pred.onnx")), "files lists no noise_pred.onnx"),
        # horizon 8, n_obs_steps 2: at most 7 rows run (the old check let 8 through)
        (
            lambda p: _edit_meta(p, lambda m: m.update(n_action_steps=8)),
            "n_action_steps 8 must be in [1, horizon - n_obs_steps + 1] = [1, 7]",
        ),
    ],
)
def test_read_bundle_refusals(tiny, tmp_path, breaker, needle):
    p = _copy(tiny, tmp_path / "b")
    breaker(p)
    with pytest.raises(BundleError) as ei:
        read_bundle(p)
    assert needle in str(ei.value)


def test_policy_refuses_graphs_that_do_not_fit_the_spec(tiny, tmp_path):
    full = tiny_meta()
    meta = dataclasses.replace(full, obs_spec={"agent_pos": full.obs_spec["agent_pos"]})
    files = {f: tiny / f for f in ("obs_encoder.onnx", "noise_pred.onnx")}
    b = write_bundle(tmp_path / "tiny" / "1", meta, files)
    with pytest.raises(BundleError, match="inputs .* differ from obs_spec keys"):
        OrtPolicy(b)


def test_write_bundle_refuses_bad_meta(tmp_path):
    meta = tiny_meta().to_json()
    del meta["obs_spec"]
    with pytest.raises(BundleError, match="missing field 'obs_spec'"):
        write_bundle(tmp_path / "x", meta, {"obs_encoder.onnx": b"", "noise_pred.onnx": b""})
    with pytest.raises(BundleError, match="files has no noise_pred.onnx"):
        write_bundle(tmp_path / "x", tiny_meta(), {"obs_encoder.onnx": b""})


@pytest.mark.parametrize("steps", [1, 10, K])
def test_policy_matches_numpy_reference_and_is_batch_independent(tiny, steps):
    pol = OrtPolicy(tiny, intra_op_threads=1)
    obs = random_obs(batch=3, seed=4)
    noise = pol.noise([11, 12, 13], steps)
    out = pol.predict(obs, noise, steps)
    assert out.shape == (3, 8, 2) and out.dtype == np.float32
    w = weights()
    cond = reference_cond(obs, w)
    x = sampler.sample(lambda x, t: reference_eps(x, t, cond, w), noise, steps, sampler.alphas_cumprod(K))
    np.testing.assert_allclose(out, (x - np.float32([0.1, -0.2])) / np.float32([2.0, 0.5]), atol=1e-5)
    for i in range(3):
        one = pol.predict({k: v[i : i + 1] for k, v in obs.items()}, noise[i : i + 1], steps)
        np.testing.assert_allclose(one[0], out[i], atol=1e-6)


def test_bundle_module_needs_no_web_stack_or_torch():
    code = (
        "import sys\n"
        "for m in ('fastapi', 'starlette', 'uvicorn', 'zenoh', 'torch', 'prometheus_client'): sys.modules[m] = None\n"
        "import server.bundle, server.sampler\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
