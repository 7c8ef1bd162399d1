"""Robot control-loop benchmark (prints, asserts nothing): tick-period jitter and the fraction of ticks served
from a fresh chunk, with prefetch on and off, over HTTP and Zenoh, optionally behind a delaying proxy.

    python -m bench.robot_loop --models-dir DIR            # starts `uvicorn server.app:app` (HTTP + Zenoh) itself
    python -m bench.robot_loop --server http://127.0.0.1:8000 --zenoh-connect tcp/127.0.0.1:7447

Each configuration runs a wall-clock-paced loop at --control-hz for --seconds on synthetic observations of the
model's spec (ActionChunker + client; no simulator, so the loop's own work is only act()). --delay-ms adds a
TCP proxy that holds back every byte from the server by that many ms (0 = direct), to show what prefetch buys
when latency exceeds a tick. Total time is bounded: configs x delays x --seconds, plus server start.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from client import ActionChunker, LatencyStats, PolicyClient, ZenohPolicyClient
from devkit.delay_proxy import DelayProxy
from server.launch import LocalServer


def synthetic_obs(spec: dict, rng: np.random.Generator) -> dict:
    """One step of observation for the spec (uint8 images, float32 low-dim in [-0.5, 0.5])."""
    return {
        k: (
            rng.integers(0, 256, s["shape"], dtype=np.uint8)
            if s["dtype"] == "uint8"
            else rng.uniform(-0.5, 0.5, s["shape"]).astype(np.float32)
        )
        for k, s in spec.items()
    }


def run_loop(policy, meta: dict, hz: float, seconds: float, prefetch_ticks: int) -> dict:
    n_act = int(meta["n_action_steps"])
    ch = ActionChunker(
        policy,
        n_act,
        hz,
        n_obs_steps=int(meta["n_obs_steps"]),
        prefetch_ticks=prefetch_ticks,
        hold_action=np.zeros(int(meta["action_dim"])),
    )
    rng = np.random.default_rng(0)
    spec = meta["obs_spec"]
    ticks = max(int(seconds * hz), 2)
    period = 1.0 / hz
    tick_s, act_s = [], []
    ch.warmup(synthetic_obs(spec, rng))
    n0 = policy.stats.count
    start = nxt = time.perf_counter()
    last = None
    for _ in range(ticks):
        t = time.perf_counter()
        if last is not None:
            tick_s.append(t - last)
        last = t
        ch.act(synthetic_obs(spec, rng))
        act_s.append(ch.last_step.act_s)
        nxt += period
        now = time.perf_counter()
        if now < nxt:
            time.sleep(nxt - now)
        else:
            nxt = now
    s = ch.stats()
    ch.close()
    new = policy.stats.timings()[-(policy.stats.count - n0) :] if policy.stats.count > n0 else []
    lat = LatencyStats(max(len(new), 1))
    for x in new:
        lat.record(x)
    rt = lat.summary()["round_trip_ms"]
    return {
        "ticks": ticks,
        "wall_s": time.perf_counter() - start,
        "tick_p50_ms": 1e3 * float(np.percentile(tick_s, 50)),
        "tick_p99_ms": 1e3 * float(np.percentile(tick_s, 99)),
        "tick_max_ms": 1e3 * max(tick_s),
        "act_p99_ms": 1e3 * float(np.percentile(act_s, 99)),
        "act_max_ms": 1e3 * max(act_s),
        "fresh_%": 100.0 * s["fresh_fraction"],
        "holds": s["holds"],
        "stale_skipped": s["actions_dropped_stale"],
        "requests": s["requests"],
        "rtt_p50_ms": rt["p50"],
        "rtt_p99_ms": rt["p99"],
    }


COLS = (
    "transport",
    "delay_ms",
    "prefetch",
    "ticks",
    "tick_p50_ms",
    "tick_p99_ms",
    "tick_max_ms",
    "act_p99_ms",
    "act_max_ms",
    "fresh_%",
    "holds",
    "stale_skipped",
    "requests",
    "rtt_p50_ms",
    "rtt_p99_ms",
)


def fmt_row(r: dict) -> str:
    out = []
    for c in COLS:
        v = r[c]
        out.append(f"{v:.1f}" if isinstance(v, float) else str(v))
    return "  ".join(x.rjust(max(len(c), 6)) for x, c in zip(out, COLS))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models-dir", default=None, help="start a server on this models dir (HTTP + Zenoh)")
    p.add_argument("--server", default=None, help="use a running server's HTTP URL instead")
    p.add_argument("--zenoh-connect", default=None, help="the running server's Zenoh endpoint (tcp/127.0.0.1:PORT)")
    p.add_argument("--model", default=None, help="model name (default: the server's default)")
    p.add_argument("--control-hz", type=float, default=10.0)
    p.add_argument("--seconds", type=float, default=4.0, help="per configuration")
    p.add_argument("--delay-ms", type=float, nargs="+", default=[0.0, 250.0])
    p.add_argument("--transports", nargs="+", choices=("http", "zenoh"), default=["http", "zenoh"])
    p.add_argument(
        "--prefetch-ticks",
        type=int,
        default=None,
        help="prefetch threshold of the 'on' runs (default n_action_steps // 2); 'off' is 0",
    )
    args = p.parse_args(argv)
    if (args.models_dir is None) == (args.server is None):
        p.error("give exactly one of --models-dir (start a server) or --server (use a running one)")
    srv = None
    if args.models_dir is not None:
        import tempfile

        srv = LocalServer(Path(args.models_dir).resolve(), Path(tempfile.mkdtemp(prefix="dpag-bench-"))).start()
        srv.wait_ready()
        url, zport = srv.url, srv.zenoh_port
    else:
        url = args.server
        zport = int(args.zenoh_connect.rsplit(":", 1)[1]) if args.zenoh_connect else None
    try:
        with PolicyClient(url, model=args.model, timeout_s=5) as h:
            info = h.info()
        if "models" in info:
            name = info.get("default_model") or info["models"][0]["name"]
            with PolicyClient(url, model=name, timeout_s=5) as h:
                info = h.info()
        meta = info
        print(
            f"model {meta['name']}: horizon {meta['horizon']}, n_obs_steps {meta['n_obs_steps']}, "
            f"n_action_steps {meta['n_action_steps']}; loop {args.control_hz:g} Hz, {args.seconds:g} s per config"
        )
        print("  ".join(c.rjust(max(len(c), 6)) for c in COLS), flush=True)
        http_port = int(url.rsplit(":", 1)[1].split("/")[0])
        for transport in args.transports:
            if transport == "zenoh" and zport is None:
                print("zenoh: skipped (no --zenoh-connect)")
                continue
            for delay in args.delay_ms:
                upstream = http_port if transport == "http" else zport
                proxy = DelayProxy(upstream, delay / 1e3) if delay > 0 else None
                port = proxy.port if proxy else upstream
                try:
                    on = args.prefetch_ticks if args.prefetch_ticks is not None else max(meta["n_action_steps"] // 2, 1)
                    for prefetch in (on, 0):
                        if transport == "http":
                            pol = PolicyClient(f"http://127.0.0.1:{port}", model=meta["name"], timeout_s=5)
                        else:
                            pol = ZenohPolicyClient(meta["name"], connect=[f"tcp/127.0.0.1:{port}"], timeout_s=5)
                        try:
                            r = run_loop(pol, meta, args.control_hz, args.seconds, prefetch)
                        finally:
                            pol.close()
                        r.update(transport=transport, delay_ms=delay, prefetch=f"{prefetch}" if prefetch else "off")
                        print(fmt_row(r), flush=True)
                finally:
                    if proxy:
                        proxy.close()
    finally:
        if srv is not None:
            srv.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
