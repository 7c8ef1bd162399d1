"""How the robots' requests spread over two replicas (prints, asserts nothing).

    python -m bench.replica_spread [BUNDLE_DIR] [--paths zenoh ray] [--robots 8] [--requests 40] [--csv OUT]

``--robots`` clients each send ``--requests`` requests back to back, all at once, to two replicas of the bundle
(default: the embedded default):

* ``zenoh``: two linked routers, the replicas Zenoh clients of one, the robots of the other, each robot a
  ``ZenohPolicyClient(failover=True)`` that takes the live replicas in turn from its own random start;
* ``zenoh-shared``: the same, with plain clients on the shared key (Zenoh routes each query to one queryable);
* ``ray``: ``server.ray_app`` with two replicas behind Serve's proxy (its power-of-two-choices router), over HTTP.

The count per replica comes from each replica's own ``dpag_requests_total`` (``server_id`` label).
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path

from client import PolicyClient, ZenohPolicyClient
from devkit.fleet import ZenohRouter, local_ray_serve
from devkit.servers import default_bundle_dir, request_obs
from server.bundle import read_bundle
from server.launch import LocalServer
from training.outputs import write_csv_rows

#: one replica's answered predicts, per series (labels in Prometheus' sorted order)
ANSWERED = r'^dpag_requests_total\{[^}]*server_id="([^"]+)",status="200"[^}]*\} (\S+)$'


def send_all(make_client: Callable, robots: int, requests: int, bundle) -> float:
    """Every robot's requests, back to back, all robots at once; returns the wall time."""
    obs = request_obs(bundle, spread=0.05)
    clients = [make_client() for _ in range(robots)]

    def run(c) -> None:
        for _ in range(requests):
            c.predict(obs)

    threads = [threading.Thread(target=run, args=(c,)) for c in clients]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    wall = time.monotonic() - t0
    for c in clients:
        c.close()
    return wall


def zenoh_spread(models: Path, workdir: Path, bundle, robots: int, requests: int, failover: bool) -> tuple[list, float]:
    with ZenohRouter(workdir) as servers_side, ZenohRouter(workdir, connect=(servers_side.endpoint,)) as robots_side:
        replicas = [LocalServer(models, workdir, zenoh_connect=(servers_side.endpoint,)).start() for _ in range(2)]
        try:
            for r in replicas:
                r.wait_ready()

            def make_client() -> ZenohPolicyClient:
                c = ZenohPolicyClient(
                    bundle.name, connect=[robots_side.endpoint], mode="client", failover=failover, timeout_s=10
                )
                if failover:
                    c.wait_for_replicas(2, 10)
                return c

            wall = send_all(make_client, robots, requests, bundle)
            return [r.requests_total("zenoh", "200") for r in replicas], wall
        finally:
            for r in replicas:
                r.stop()


def ray_spread(models: Path, bundle, robots: int, requests: int) -> tuple[list, float]:
    with local_ray_serve(models, replicas=2, cpus_per_replica=1) as url:
        wall = send_all(lambda: PolicyClient(url, model=bundle.name, timeout_s=10), robots, requests, bundle)
        counts: dict[str, float] = {}
        deadline = time.monotonic() + 30
        while len(counts) < 2 and time.monotonic() < deadline:  # each scrape reaches one replica
            text = urllib.request.urlopen(url + "/metrics", timeout=10).read().decode()
            scraped: dict[str, float] = {}
            for sid, n in re.findall(ANSWERED, text, re.M):
                scraped[sid] = scraped.get(sid, 0.0) + float(n)
            for sid, n in scraped.items():  # the load is over: a replica's counts no longer move
                counts[sid] = max(counts.get(sid, 0.0), n)
        return sorted(counts.values(), reverse=True), wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.replica_spread", description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    paths = ("zenoh", "zenoh-shared", "ray")
    p.add_argument("--paths", nargs="+", choices=paths, default=list(paths))
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--requests", type=int, default=40)
    p.add_argument("--csv", type=Path, default=None)
    a = p.parse_args(argv)
    bundle_dir = a.bundle or default_bundle_dir()
    bundle = read_bundle(bundle_dir)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-spread-") as tmp:
        models = Path(tmp) / "models"
        shutil.copytree(bundle_dir, models / bundle.name / bundle.version)
        for path in a.paths:
            if path == "ray":
                counts, wall = ray_spread(models, bundle, a.robots, a.requests)
            else:
                counts, wall = zenoh_spread(models, Path(tmp) / path, bundle, a.robots, a.requests, path == "zenoh")
            total = a.robots * a.requests
            rows.append(
                {
                    "path": path,
                    "robots": a.robots,
                    "requests": total,
                    "replica_a": counts[0] if counts else 0,
                    "replica_b": counts[1] if len(counts) > 1 else 0,
                    "share_of_busier_%": 100 * max(counts or [0]) / total,
                    "requests_per_s": total / wall,
                }
            )
            print(rows[-1], flush=True)
    print(f"\n{bundle.name}: {a.robots} robots x {a.requests} requests over two replicas")
    print(f"{'path':13} {'replica a':>9} {'replica b':>9} {'busier %':>8} {'req/s':>7}")
    for r in rows:
        print(
            f"{r['path']:13} {r['replica_a']:>9.0f} {r['replica_b']:>9.0f} {r['share_of_busier_%']:>8.1f} "
            f"{r['requests_per_s']:>7.1f}"
        )
    if a.csv:
        write_csv_rows(rows, a.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
