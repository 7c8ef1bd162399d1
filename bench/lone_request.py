"""What the batcher's thread hop costs a lone request, against computing it on the event loop (prints, no asserts).

    python -m bench.lone_request [BUNDLE_DIR | --tiny] [--runs 5] [--n 2000] [--seconds 10] [--loop uvloop|asyncio]
                                 [--csv OUT]

In one process, on the event loop uvicorn runs (uvloop when installed), the two paths interleaved request by
request:
* batcher: a validated job queued to the model's ``server.batcher.Batcher`` and awaited, as every transport does;
* inline: the same ``OrtPolicy.predict`` called on the event loop itself, as an openpi-style server does.

Each run is a fresh batcher; the summary is the median over runs, with their spread. The difference of the two
paths is all that a lone-request path without the hop could save; the inline path holds the
event loop for the whole compute, so no other request is read, validated or batched meanwhile.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path

import numpy as np

from devkit.servers import default_bundle_dir, request_obs
from server.batcher import Batcher, Job
from server.bundle import read_bundle
from server.metrics import Metrics
from server.runtime import OrtPolicy
from training.outputs import write_csv_rows


async def measure(policy: OrtPolicy, bundle, steps: int, n: int, seconds: float) -> dict[str, list[float]]:
    batcher = Batcher(bundle.name, policy, Metrics("bench"), max_batch_size=16, max_queue_delay_s=0.002, capacity=64)
    obs = request_obs(bundle)
    obs1 = {k: v[None] for k, v in obs.items()}
    lat: dict[str, list[float]] = {"batcher": [], "inline": []}
    t_end = time.monotonic() + seconds
    try:
        for i in range(n + 20):
            t0 = time.perf_counter()
            job = Job(obs, i, steps, str(i), "bench", time.monotonic() + 10)
            await asyncio.wrap_future(batcher.submit(job))
            t1 = time.perf_counter()
            policy.predict(obs1, policy.noise([i], steps), steps)
            await asyncio.sleep(0)  # the inline path still yields once, as a handler does before it answers
            t2 = time.perf_counter()
            if i >= 20:
                lat["batcher"].append(t1 - t0)
                lat["inline"].append(t2 - t1)
            if time.monotonic() > t_end:
                break
    finally:
        batcher.close(0)
        batcher.join(5)
    return lat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", nargs="?", default=str(default_bundle_dir()))
    ap.add_argument("--tiny", action="store_true", help="the hand-built tiny bundle, whose inference is nearly free")
    ap.add_argument("--runs", type=int, default=5, help="fresh measurements; the summary is their median")
    ap.add_argument("--n", type=int, default=2000, help="requests per path (bounded also by --seconds)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--steps", type=int, default=None, help="num_inference_steps (default: the bundle's default)")
    ap.add_argument("--loop", choices=("uvloop", "asyncio"), default="uvloop", help="uvicorn's default is uvloop")
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args()
    if args.tiny:
        from devkit.tiny_bundle import make_tiny_bundle

        args.bundle = make_tiny_bundle(Path(tempfile.mkdtemp(prefix="tiny-bundle-")))
    bundle = read_bundle(args.bundle)
    steps = args.steps or bundle.default_steps
    policy = OrtPolicy(bundle, intra_op_threads=1)
    run_loop = asyncio.run
    if args.loop == "uvloop":
        import uvloop

        run_loop = uvloop.run
    print(f"bundle {bundle.name}/{bundle.version}, {steps} steps, 1 ORT thread, {args.loop} event loop")
    rows = []
    for run in range(args.runs):
        lat = run_loop(measure(policy, bundle, steps, args.n, args.seconds))
        hop = np.asarray(lat["batcher"]) - np.asarray(lat["inline"])
        for path, xs in (*lat.items(), ("hop (paired difference)", hop)):
            p50, p99 = (float(np.percentile(np.asarray(xs) * 1000, q)) for q in (50, 99))
            rows.append(
                {
                    "bundle": f"{bundle.name}/{bundle.version}",
                    "loop": args.loop,
                    "run": run,
                    "path": path,
                    "p50_ms": p50,
                    "p99_ms": p99,
                    "n": len(xs),
                }
            )
    print(f"{'path':24s} {'p50 ms, median [min, max] over runs':>36s} {'p99 ms, median':>15s}")
    for path in dict.fromkeys(r["path"] for r in rows):
        p50s = [r["p50_ms"] for r in rows if r["path"] == path]
        p99s = [r["p99_ms"] for r in rows if r["path"] == path]
        spread = f"{np.median(p50s):.3f} [{min(p50s):.3f}, {max(p50s):.3f}]"
        print(f"{path:24s} {spread:>36s} {np.median(p99s):15.3f}")
    if args.csv:
        write_csv_rows(rows, args.csv)
        print(f"wrote {args.csv}")


if __name__ == "__main__":
    main()
