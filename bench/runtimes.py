"""onnxruntime against OpenVINO on one bundle's U-Net, side by side in one run (prints, asserts nothing).

    python -m bench.runtimes [BUNDLE_DIR] [--batches 1 8 16] [--calls 60]

Both runtimes load the same graphs (``server.runtime.OrtPolicy`` and ``OpenVinoPolicy``, 1 thread each). For each
batch size the noise predictor is called ``--calls`` times per runtime, interleaved over 3 rounds; the better
median per runtime is printed, with their ratio. Printed too: the largest difference between the two runtimes'
DDIM-16 chunks for the same observations and noise.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from devkit.servers import default_bundle_dir, request_obs
from server.bundle import read_bundle
from server.runtime import OpenVinoPolicy, OrtPolicy


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 16])
    p.add_argument("--calls", type=int, default=60)
    a = p.parse_args(argv)
    b = read_bundle(a.bundle or default_bundle_dir())
    pols = {"onnxruntime": OrtPolicy(b, intra_op_threads=1), "openvino": OpenVinoPolicy(b, intra_op_threads=1)}
    rng = np.random.default_rng(0)
    print(f"{b.name} v{b.version}: noise predictor per call, 1 thread, best of 3 interleaved medians")
    for batch in a.batches:
        obs = {k: np.stack([request_obs(b, s, 0.05)[k] for s in range(batch)]) for k in b.obs_spec}
        cond = pols["onnxruntime"].encode(obs)
        x = rng.standard_normal((batch, b.horizon, b.action_dim)).astype(np.float32)
        t = np.full((batch,), b.num_train_timesteps // 2, np.int64)
        best = {}
        for _ in range(3):
            for name, pol in pols.items():
                times = []
                for _ in range(a.calls):
                    t0 = time.perf_counter()
                    pol._run_eps(x, t, cond)
                    times.append(time.perf_counter() - t0)
                best[name] = min(best.get(name, np.inf), statistics.median(times[10:]) * 1e3)
        noise = pols["onnxruntime"].noise(list(range(batch)), 16)
        diff = np.abs(pols["openvino"].predict(obs, noise, 16) - pols["onnxruntime"].predict(obs, noise, 16)).max()
        print(
            f"batch {batch:2d}: onnxruntime {best['onnxruntime']:.2f} ms, OpenVINO {best['openvino']:.2f} ms "
            f"(OpenVINO / ORT {best['openvino'] / best['onnxruntime']:.2f}); DDIM-16 chunks differ by {diff:.1e}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
