"""The OpenVINO runtime (DPAG_RUNTIME=openvino) answers what onnxruntime answers, and serves the same API."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from client import wire
from devkit.server_harness import ServerThread
from devkit.servers import request_obs
from server.bundle import read_bundle
from server.config import Settings
from server.runtime import OpenVinoPolicy, OrtPolicy, make_policy


def test_openvino_policy_matches_onnxruntime(tiny_bundle):
    b = read_bundle(tiny_bundle)
    ort, ov = OrtPolicy(b, intra_op_threads=1), OpenVinoPolicy(b, intra_op_threads=1)
    obs = {k: np.stack([request_obs(b, s)[k] for s in range(3)]) for k in b.obs_spec}
    for steps in (b.num_train_timesteps, 10):
        noise = ort.noise([1, 2, 3], steps)
        np.testing.assert_allclose(ov.predict(obs, noise, steps), ort.predict(obs, noise, steps), atol=1e-4)
    with pytest.raises(ValueError, match="runtime must be one of"):
        make_policy(b, "tensorrt")


def test_server_on_openvino_answers_like_onnxruntime(models_dir):
    b = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    body = wire.packb({"obs": request_obs(b), "seed": 4})
    answers = {}
    for runtime in ("onnxruntime", "openvino"):
        s = Settings(
            models_dir=models_dir, max_queue_delay_ms=0.0, ort_intra_threads=1, log_level="warning", runtime=runtime
        )
        with ServerThread(s) as srv:
            r = httpx.post(srv.url + "/v1/predict", content=body, headers={"content-type": "application/msgpack"})
            assert r.status_code == 200
            answers[runtime] = wire.unpackb(r.content)["actions"]
    np.testing.assert_allclose(answers["openvino"], answers["onnxruntime"], atol=1e-4)


def test_runtime_settings_are_checked():
    assert Settings.from_env({"DPAG_RUNTIME": "openvino"}).runtime == "openvino"
    with pytest.raises(ValueError, match="DPAG_RUNTIME"):
        Settings.from_env({"DPAG_RUNTIME": "tvm"})
    with pytest.raises(ValueError, match="DPAG_INFERENCE_PRECISION"):
        Settings.from_env({"DPAG_INFERENCE_PRECISION": "fp8"})
