"""Sustained load on a real server: N clients for T seconds over HTTP, then over Zenoh (prints, asserts nothing).

    python -m bench.load [BUNDLE_DIR] [--clients 16] [--seconds 60] [--reloads 50]

One ``uvicorn server.app:app`` subprocess (HTTP + a Zenoh peer on tcp/127.0.0.1) serves the bundle (default:
the embedded default). For each transport, ``--clients`` threads, each with its own client
(``PolicyClient`` / ``ZenohPolicyClient`` in query mode), send predict requests back to back for
``--seconds``; every loop is bounded by that time. During the Zenoh phase ``POST /v1/admin/reload`` runs
``--reloads`` times, evenly spread (each reload loads the models afresh and retires the old ones).
Printed per phase: requests, throughput, round-trip p50/p99, failures by error type, and the server's RSS
(VmRSS) after a warm-up, at the end, and its growth.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

from client import PolicyClient, PolicyError, ZenohPolicyClient
from devkit.servers import default_bundle_dir, request_obs, serving
from server.bundle import read_bundle
from server.launch import LocalServer


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def phase(transport: str, srv: LocalServer, bundle, clients: int, seconds: float, reloads: int) -> dict:
    def make_client():
        if transport == "http":
            return PolicyClient(srv.url, timeout_s=10)
        return ZenohPolicyClient(bundle.name, connect=[srv.zenoh_endpoint], timeout_s=10)

    pool = [make_client() for _ in range(clients)]
    for c in pool:  # warm-up: every client's connection open and one chunk computed
        c.predict(request_obs(bundle, 0, 0.1))
    rss_start = rss_mb(srv.proc.pid)
    rtts: list[list[float]] = [[] for _ in pool]
    failures: Counter = Counter()
    lock = threading.Lock()
    t_end = time.monotonic() + seconds

    def run(i: int) -> None:
        obs = request_obs(bundle, i, 0.1)
        while time.monotonic() < t_end:
            t0 = time.perf_counter()
            try:
                pool[i].predict(obs)
                rtts[i].append(time.perf_counter() - t0)
            except PolicyError as e:
                with lock:
                    failures[f"{type(e).__name__}:{e.code}"] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    done_reloads = 0
    if reloads:
        with httpx.Client(base_url=srv.url, timeout=60) as admin:
            for k in range(reloads):
                time.sleep(max(0.0, t0 + (k + 1) * seconds / (reloads + 1) - time.perf_counter()))
                done_reloads += admin.post("/v1/admin/reload").status_code == 200
    for t in threads:
        t.join(seconds + 30)
    wall = time.perf_counter() - t0
    rss_end = rss_mb(srv.proc.pid)
    for c in pool:
        c.close()
    lat = np.concatenate([np.asarray(r) for r in rtts]) * 1e3
    return {
        "transport": transport,
        "clients": clients,
        "seconds": wall,
        "requests": int(lat.size),
        "throughput": lat.size / wall,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "failures": dict(failures),
        "reloads": done_reloads,
        "rss_start_mb": rss_start,
        "rss_end_mb": rss_end,
        "rss_growth_%": 100.0 * (rss_end / rss_start - 1),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--reloads", type=int, default=50, help="admin reloads during the Zenoh phase")
    p.add_argument("--transports", nargs="+", default=["http", "zenoh"], choices=["http", "zenoh"])
    a = p.parse_args(argv)
    bundle_dir = (a.bundle or default_bundle_dir()).resolve()
    bundle = read_bundle(bundle_dir)
    rows = []
    with serving(bundle_dir) as srv:
        for tr in a.transports:
            print(f"{tr}: {a.clients} clients x {a.seconds:g} s ...", flush=True)
            rows.append(phase(tr, srv, bundle, a.clients, a.seconds, a.reloads if tr == "zenoh" else 0))
    print(f"\n{bundle.name} v{bundle.version}, server: 1 uvicorn process, ORT 1 thread; this machine's cores shared")
    print(
        f"{'transport':>9} {'clients':>7} {'requests':>8} {'chunks/s':>8} {'p50 ms':>7} {'p99 ms':>7} "
        f"{'reloads':>7} {'RSS MB start -> end':>20} {'growth':>7}  failures"
    )
    for r in rows:
        print(
            f"{r['transport']:>9} {r['clients']:>7} {r['requests']:>8} {r['throughput']:>8.1f} {r['p50_ms']:>7.1f} "
            f"{r['p99_ms']:>7.1f} {r['reloads']:>7} {r['rss_start_mb']:>9.0f} -> {r['rss_end_mb']:<8.0f} "
            f"{r['rss_growth_%']:>6.1f}%  {r['failures'] or 0}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
