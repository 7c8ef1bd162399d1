"""What several benchmarks share: the embedded default bundle, a valid request observation, a server serving one
bundle."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from server.config import DEFAULT_MODELS_DIR, EMBEDDED_DEFAULT_MODEL
from server.launch import LocalServer
from server.registry import version_key


def default_bundle_dir() -> Path:
    """The embedded default bundle (``server/default_models/<name>/<version>``), as the server serves it."""
    versions = (DEFAULT_MODELS_DIR / EMBEDDED_DEFAULT_MODEL).glob("*/model.json")
    return max((p.parent for p in versions), key=lambda d: version_key(d.name))


def request_obs(bundle, seed: int = 0, spread: float = 1.0) -> dict[str, np.ndarray]:
    """A valid ``(n_obs_steps, *shape)`` observation per key: uint8 images, floats in [-spread, spread]."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, s in bundle.obs_spec.items():
        shape = (bundle.n_obs_steps, *s["shape"])
        out[k] = (
            rng.integers(0, 256, shape, dtype=np.uint8)
            if s["dtype"] == "uint8"
            else rng.uniform(-spread, spread, shape).astype(np.float32)
        )
    return out


@contextmanager
def serving(bundle_dir: Path, zenoh: bool = True) -> Iterator[LocalServer]:
    """``uvicorn server.app:app`` (HTTP, and Zenoh on a free loopback port) serving only this bundle, from a
    temporary models dir; stopped on exit."""
    from server.bundle import read_bundle

    bundle = read_bundle(bundle_dir)
    with tempfile.TemporaryDirectory(prefix="bench-") as tmp:
        models = Path(tmp) / "models"
        shutil.copytree(bundle_dir, models / bundle.name / bundle.version)
        srv = LocalServer(models, Path(tmp), zenoh=zenoh).start().wait_ready()
        try:
            yield srv
        finally:
            srv.stop()
