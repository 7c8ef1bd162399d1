"""How many robots one server carries (after xinfer's "robots per GPU"; prints, asserts nothing).

    python -m bench.capacity [BUNDLE_DIR] [--robots 1 2 4 8 12 16 24] [--seconds 10] [--control-hz 10]

One ``uvicorn server.app:app`` subprocess (HTTP + Zenoh on tcp/127.0.0.1, dynamic batching on) serves the
bundle (default: the embedded default). For each N, N simulated robots run at ``--control-hz``. Each robot
is a wall-clock loop calling ``ActionChunker.act`` with its own client, so each needs a chunk every
n_action_steps ticks, and each starts at a random phase. A robot "holds" when no chunk covers a tick. The
capacity is the largest N for which no robot ever holds and the p99 round trip stays under half a chunk
period. Measured over HTTP and Zenoh. The closed-form estimate beside it is
N ~ throughput / (control_hz / n_action_steps), with the throughput that N robots achieved.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np

from client import ActionChunker, PolicyClient, ZenohPolicyClient
from devkit.servers import default_bundle_dir, serving
from server.bundle import read_bundle
from server.launch import LocalServer
from training.outputs import write_csv_rows


def robot(make_client, bundle, hz: float, seconds: float, phase_s: float, out: dict) -> None:
    client = make_client()
    rng = np.random.default_rng(int(phase_s * 1e6))
    spec = {k: s for k, s in bundle.obs_spec.items()}

    def obs():
        return {
            k: (
                rng.integers(0, 256, s["shape"], dtype=np.uint8)
                if s["dtype"] == "uint8"
                else rng.uniform(-0.05, 0.05, s["shape"]).astype(np.float32)
            )
            for k, s in spec.items()
        }

    ch = ActionChunker(client, bundle.n_action_steps, hz, n_obs_steps=bundle.n_obs_steps)
    time.sleep(phase_s)
    ch.warmup(obs())
    period = 1.0 / hz
    n0 = client.stats.count
    next_t = time.perf_counter()
    t_end = next_t + seconds
    while next_t < t_end:
        ch.act(obs())
        next_t += period
        time.sleep(max(0.0, next_t - time.perf_counter()))
    st = ch.stats()
    rtts = [t.round_trip_ms for t in client.stats.timings()[-(client.stats.count - n0) :]]
    out.update(holds=st["hold_ticks"] + st["none_ticks"], ticks=st["ticks"], rtts=rtts)
    ch.close()
    client.close()


def measure(transport: str, srv: LocalServer, bundle, n: int, hz: float, seconds: float) -> dict:
    if transport == "http":

        def make():
            return PolicyClient(srv.url, timeout_s=5)
    else:

        def make():
            return ZenohPolicyClient(bundle.name, connect=[srv.zenoh_endpoint], timeout_s=5)

    period_chunk = bundle.n_action_steps / hz
    rng = np.random.default_rng(n)
    outs = [{} for _ in range(n)]
    threads = [
        threading.Thread(target=robot, args=(make, bundle, hz, seconds, float(rng.uniform(0, period_chunk)), outs[i]))
        for i in range(n)
    ]
    t0 = time.perf_counter()
    [t.start() for t in threads]
    [t.join(seconds + 60) for t in threads]
    wall = time.perf_counter() - t0
    rtts = np.concatenate([np.asarray(o.get("rtts", []), float) for o in outs])
    holds = sum(o.get("holds", 0) for o in outs)
    p99 = float(np.percentile(rtts, 99)) if rtts.size else float("nan")
    return {
        "transport": transport,
        "robots": n,
        "holds": holds,
        "requests": int(rtts.size),
        "p50_ms": float(np.percentile(rtts, 50)) if rtts.size else float("nan"),
        "p99_ms": p99,
        "chunks_per_s": rtts.size / wall,
        "ok": holds == 0 and p99 < 500.0 * period_chunk,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4, 8, 12, 16, 24])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--control-hz", type=float, default=10.0)
    p.add_argument("--transports", nargs="+", default=["http", "zenoh"], choices=["http", "zenoh"])
    p.add_argument("--csv", type=Path, default=None, help="also write the table's rows, with the bundle's name")
    a = p.parse_args(argv)
    bundle_dir = (a.bundle or default_bundle_dir()).resolve()
    bundle = read_bundle(bundle_dir)
    need = a.control_hz / bundle.n_action_steps  # chunks per second one robot needs
    rows = []
    with serving(bundle_dir) as srv:
        for tr in a.transports:
            for n in a.robots:
                r = measure(tr, srv, bundle, n, a.control_hz, a.seconds)
                rows.append(r)
                print(
                    f"{tr} {n:3d} robots: holds {r['holds']}, p99 {r['p99_ms']:.0f} ms, "
                    f"{r['chunks_per_s']:.1f} chunks/s",
                    flush=True,
                )
                if not r["ok"] and n >= 4:
                    break  # past capacity: larger N only holds more
    half = 500.0 * bundle.n_action_steps / a.control_hz
    print(
        f"\n{bundle.name} v{bundle.version}: {a.control_hz:g} Hz robots, a chunk every {bundle.n_action_steps} ticks "
        f"({need:.2f} chunks/s each); ok = no hold and p99 < {half:.0f} ms"
    )
    print(f"{'transport':>9} {'robots':>6} {'holds':>6} {'p50 ms':>7} {'p99 ms':>7} {'chunks/s':>9} {'ok':>4}")
    for r in rows:
        print(
            f"{r['transport']:>9} {r['robots']:>6} {r['holds']:>6} {r['p50_ms']:>7.1f} {r['p99_ms']:>7.1f} "
            f"{r['chunks_per_s']:>9.1f} {'yes' if r['ok'] else 'no':>4}"
        )
    if a.csv:
        write_csv_rows([{"model": bundle.name, **r} for r in rows], a.csv)
    for tr in a.transports:
        ok = [r for r in rows if r["transport"] == tr and r["ok"]]
        if ok:
            best = max(ok, key=lambda r: r["robots"])
            top = max(r["chunks_per_s"] for r in rows if r["transport"] == tr)
            print(
                f"{tr}: capacity {best['robots']} robots; throughput / need = {top:.1f} / {need:.2f} "
                f"= {top / need:.0f} by the formula"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
