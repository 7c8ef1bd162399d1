"""What several benchmarks share: the embedded default bundle and a valid request observation for any bundle."""

from __future__ import annotations

from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def default_bundle_dir() -> Path:
    """The embedded default bundle (``server/default_models/<name>/<version>``), as the server serves it."""
    return next(p for p in sorted((REPO / "server" / "default_models").glob("*/*")) if (p / "model.json").exists())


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
