"""/healthz latency while clients flood predict with bodies that are expensive to decode (prints, asserts nothing).

    python -m bench.health_flood [--seconds 15] [--clients 4]

A real uvicorn server in this process serves the hand-built tiny bundle of tests/. Two floods run for
``--seconds`` each:
* msgpack: every client posts a 6.3 MB map of 500,000 keys. The server refuses it (400) as it reads the map
  header (at most 1,024 keys);
* mixed: half the clients post that, and the other half a 6.8 MB JSON body. JSON is decoded off the event loop,
  but the decoder holds the GIL.
Meanwhile one client polls ``GET /healthz`` every 50 ms. Printed: the flood's status codes and /healthz
p50 / p99 / max.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np

from devkit.server_harness import ServerThread
from devkit.tiny_bundle import make_tiny_bundle
from server.config import Settings

BIG_MSGPACK = msgpack.packb({"obs": {f"k{i}": i for i in range(500_000)}})
BIG_JSON = json.dumps({"obs": {"agent_pos": [[0.1, 0.1]] * 2}, "pad": ["x" * 64] * 100_000}).encode()


def flood(url: str, bodies: list[tuple[bytes, str]], seconds: float) -> tuple[list[int], list[float]]:
    stop = time.monotonic() + seconds
    codes: list[int] = []

    def client(body: bytes, ctype: str) -> None:
        with httpx.Client(base_url=url, timeout=60) as c:
            while time.monotonic() < stop:
                codes.append(c.post("/v1/predict", content=body, headers={"content-type": ctype}).status_code)

    threads = [threading.Thread(target=client, args=b) for b in bodies]
    for t in threads:
        t.start()
    lat = []
    with httpx.Client(base_url=url, timeout=10) as h:
        time.sleep(1.0)
        while time.monotonic() < stop - 1.0:
            t0 = time.perf_counter()
            h.get("/healthz")
            lat.append(1e3 * (time.perf_counter() - t0))
            time.sleep(0.05)
    for t in threads:
        t.join()
    return codes, lat


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--clients", type=int, default=4)
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="flood-"))
    make_tiny_bundle(tmp / "models")
    mp, js = (BIG_MSGPACK, "application/msgpack"), (BIG_JSON, "application/json")
    half = a.clients // 2
    print(f"bodies: msgpack {len(BIG_MSGPACK) / 1e6:.1f} MB, JSON {len(BIG_JSON) / 1e6:.1f} MB; {a.clients} clients")
    with ServerThread(Settings(models_dir=tmp / "models", log_level="error")) as srv:
        for name, bodies in (("msgpack", [mp] * a.clients), ("mixed", [mp] * (a.clients - half) + [js] * half)):
            codes, lat = flood(srv.url, bodies, a.seconds)
            print(
                f"{name:>8} flood: {len(codes)} requests, statuses {sorted(set(codes))}; /healthz n={len(lat)} "
                f"p50 {statistics.median(lat):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms, max {max(lat):.1f} ms"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
