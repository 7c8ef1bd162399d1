"""DPAG_RUNTIME=cuda (onnxruntime-gpu's CUDA execution provider): where it cannot run, a clear refusal at start."""

from __future__ import annotations

import onnxruntime as ort
import pytest

from devkit.tiny_bundle import make_tiny_bundle
from server.bundle import BundleError, read_bundle
from server.config import Settings
from server.launch import LocalServer
from server.runtime import cuda_refusal, make_policy

no_cuda = pytest.mark.skipif(
    "CUDAExecutionProvider" in ort.get_available_providers(), reason="this onnxruntime has its CUDA provider"
)


def test_the_runtime_setting_takes_cuda():
    assert Settings.from_env({"DPAG_RUNTIME": "cuda"}).runtime == "cuda"


@no_cuda
def test_without_the_cuda_provider_the_server_refuses_to_start_naming_the_fix(tmp_path):
    make_tiny_bundle(tmp_path / "models")
    refused = cuda_refusal()
    assert refused is not None and "onnxruntime-gpu" in refused and "CPUExecutionProvider" in refused
    srv = LocalServer(tmp_path / "models", tmp_path, zenoh=False, env={"DPAG_RUNTIME": "cuda"}).start()
    try:
        with pytest.raises(RuntimeError, match="server exited") as ei:
            srv.wait_ready(60)
    finally:
        srv.kill()
    assert "DPAG_RUNTIME=cuda needs onnxruntime's CUDA execution provider" in str(ei.value)
    with pytest.raises(BundleError, match="onnxruntime-gpu"):
        make_policy(read_bundle(next((tmp_path / "models").glob("*/*"))), "cuda")
