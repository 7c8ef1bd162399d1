"""Per-chunk latency and throughput of the policy server, beside an openpi-style reference (prints, no asserts).

    python -m bench.serve_latency [BUNDLE_DIR | --tiny] [--n 200] [--seconds 2] [--steps N] [--baseline DIR] [--csv OUT]

BUNDLE_DIR defaults to the embedded default bundle (server/default_models/<name>/<version>); ``--tiny`` serves the
hand-built bundle of devkit/tiny_bundle.py, whose inference is nearly free.  In one run:
* latency p50/p99 at batch 1: bare onnxruntime in-process (OrtPolicy.predict with per-seed noise), over HTTP
  (msgpack, kept-alive connection), over Zenoh (a querier on tcp/127.0.0.1) and over our WebSocket against a real
  `uvicorn server.app:app` subprocess (and over HTTP and the WebSocket on a server with
  DPAG_INLINE_LONE_REQUESTS=0, whose lone requests cross to the batcher's thread and back; over HTTP on a server on uvicorn's pure-Python h11 + asyncio,
  to show what httptools + uvloop buy, and on a --baseline checkout's server; the HTTP rows are interleaved
  request by request), and over an openpi-style WebSocket server (bench/openpi_style_server.py,
  its own process, same OrtPolicy), with the overhead each adds over bare onnxruntime;
* throughput (chunks/s) with 1, 4 and 16 concurrent HTTP clients, dynamic batching on and off.
Every loop is bounded by --n requests or --seconds.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from client import wire
from devkit.servers import default_bundle_dir, request_obs
from server.bundle import read_bundle
from server.launch import LocalServer, free_port
from server.runtime import OrtPolicy
from training.outputs import write_csv_rows

REPO = Path(__file__).resolve().parents[1]

# uvicorn without httptools and uvloop, as a plain `pip install uvicorn` runs it
PURE_PYTHON_UVICORN = ("--http", "h11", "--loop", "asyncio")


def pct(xs):
    a = np.asarray(xs) * 1000
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def server(
    bundle,
    tmp: Path,
    *,
    batching: bool,
    zenoh: bool,
    threads: int,
    uvicorn_args: tuple = (),
    checkout: Path = REPO,
    inline: bool = True,
) -> LocalServer:
    """`uvicorn server.app:app` on a models dir holding only this bundle, started and ready; ``inline``:
    DPAG_INLINE_LONE_REQUESTS."""
    models = tmp / ("models-b" if batching else "models-nb")
    dst = models / bundle.name / bundle.version
    if not dst.exists():
        shutil.copytree(bundle.path, dst)
    env = {
        "DPAG_ORT_INTRA_THREADS": str(threads),
        "DPAG_QUEUE_CAPACITY": "256",
        "DPAG_MAX_BATCH_SIZE": "16" if batching else "1",
        "DPAG_MAX_QUEUE_DELAY_MS": "2" if batching else "0",
        "DPAG_INLINE_LONE_REQUESTS": "1" if inline else "0",
    }
    args = ("--no-access-log", *uvicorn_args)
    srv = LocalServer(models, tmp, zenoh=zenoh, env=env, uvicorn_args=args, checkout=checkout)
    return srv.start().wait_ready()


def http_predict(conn, path, body):
    conn.request("POST", path, body=body, headers={"Content-Type": "application/msgpack"})
    r = conn.getresponse()
    data = r.read()
    if r.status != 200:
        raise RuntimeError(f"HTTP {r.status}: {data[:200]!r}")
    return data


def latency_http(ports, path, bundle, steps, n, seconds):
    """Round trips to several HTTP servers, interleaved request by request (so a change in the machine's load
    hits every server alike); one latency list per port."""
    conns = [http.client.HTTPConnection("127.0.0.1", p, timeout=30) for p in ports]
    obs = request_obs(bundle)
    lats, t_end = [[] for _ in ports], time.monotonic() + seconds * len(ports)
    for i in range(n + 5):
        body = wire.packb({"obs": obs, "seed": i, "num_inference_steps": steps})
        for conn, lat in zip(conns, lats):
            t0 = time.perf_counter()
            wire.unpackb(http_predict(conn, path, body))
            if i >= 5:
                lat.append(time.perf_counter() - t0)
        if time.monotonic() > t_end:
            break
    for conn in conns:
        conn.close()
    return lats


def latency_zenoh(zport, bundle, steps, n, seconds):
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zport}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    obs = request_obs(bundle)
    lat = []
    with zenoh.open(cfg) as z:
        q = z.declare_querier(f"dpag/models/{bundle.name}/predict", timeout=30)
        deadline = time.monotonic() + 10
        while not q.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        t_end = time.monotonic() + seconds
        for i in range(n + 5):
            body = wire.packb({"obs": obs, "seed": i, "num_inference_steps": steps})
            t0 = time.perf_counter()
            replies = list(q.get(payload=body))
            if not replies or replies[0].ok is None:
                raise RuntimeError("zenoh predict failed")
            wire.unpackb(replies[0].ok.payload.to_bytes())
            if i >= 5:
                lat.append(time.perf_counter() - t0)
            if time.monotonic() > t_end:
                break
        q.undeclare()
    return lat


def latency_ws(uri, bundle, steps, n, seconds, full_request: bool):
    """Round trips over a WebSocket: our server takes a full request (seed, steps); the openpi-style reference
    takes the bare observation dict, as openpi-client sends it."""
    from websockets.sync.client import connect

    obs = request_obs(bundle)
    lat, t_end = [], time.monotonic() + seconds
    with connect(uri, compression=None, max_size=None) as ws:
        wire.unpackb(ws.recv())  # the model info sent on connect
        for i in range(n + 5):
            msg = {"obs": obs, "seed": i, "num_inference_steps": steps} if full_request else obs
            body = wire.packb(msg)
            t0 = time.perf_counter()
            ws.send(body)
            reply = ws.recv()
            if isinstance(reply, str):
                raise RuntimeError(f"websocket predict failed: {reply[:200]}")
            wire.unpackb(reply)
            if i >= 5:
                lat.append(time.perf_counter() - t0)
            if time.monotonic() > t_end:
                break
    return lat


def openpi_style_latency(bundle, steps, n, seconds, threads):
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.openpi_style_server",
            str(bundle.path),
            str(port),
            "--threads",
            str(threads),
        ],
        cwd=REPO,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                return latency_ws(f"ws://127.0.0.1:{port}", bundle, steps, n, seconds, full_request=False)
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise SystemExit("the openpi-style reference server did not start") from None
                time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(10)


def throughput(port, path, bundle, steps, clients, seconds):
    obs = request_obs(bundle)
    counts = [0] * clients
    errors = []
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def worker(ci):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        start.wait()
        i = 0
        try:
            while time.monotonic() < stop_at[0] and i < 100_000:
                http_predict(
                    conn, path, wire.packb({"obs": obs, "seed": ci * 100_000 + i, "num_inference_steps": steps})
                )
                i += 1
        except Exception as e:  # noqa: BLE001 - report, do not hide
            errors.append(repr(e))
        counts[ci] = i
        conn.close()

    threads = [threading.Thread(target=worker, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    stop_at[0] = time.monotonic() + seconds
    t0 = time.monotonic()
    start.wait()
    for t in threads:
        t.join()
    dt = time.monotonic() - t0
    return sum(counts) / dt, errors


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", nargs="?", default=str(default_bundle_dir()))
    ap.add_argument(
        "--tiny",
        action="store_true",
        help="serve the hand-built tiny bundle of tests/ instead: "
        "inference costs almost nothing, so what is left is transport, codec and framework",
    )
    ap.add_argument("--n", type=int, default=200, help="latency samples per path (bounded also by --seconds)")
    ap.add_argument("--seconds", type=float, default=2.0, help="time bound of each latency path / throughput cell")
    ap.add_argument("--steps", type=int, default=None, help="num_inference_steps (default: the bundle's default)")
    ap.add_argument("--threads", type=int, default=None, help="ORT intra-op threads (default: server default)")
    ap.add_argument("--csv", type=Path, default=None, help="also write the figures to this CSV")
    ap.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="a checkout of another revision (git worktree add DIR REV): its server answers HTTP in the same run",
    )
    args = ap.parse_args()
    if args.tiny:
        from devkit.tiny_bundle import make_tiny_bundle

        args.bundle = make_tiny_bundle(Path(tempfile.mkdtemp(prefix="tiny-bundle-")))
    try:
        bundle = read_bundle(args.bundle)
    except Exception as e:  # noqa: BLE001
        raise SystemExit(f"cannot read bundle {args.bundle}: {e}") from None
    steps = args.steps or bundle.default_steps
    from server.runtime import default_intra_op_threads

    threads = args.threads or default_intra_op_threads()
    print(
        f"bundle {bundle.name}/{bundle.version} ({bundle.path}); horizon {bundle.horizon} x action_dim "
        f"{bundle.action_dim}; {steps} steps; ORT intra-op threads {threads}; cpu_count {os.cpu_count()}"
    )

    pol = OrtPolicy(bundle, intra_op_threads=threads)
    obs1 = {k: v[None] for k, v in request_obs(bundle).items()}
    bare, t_end = [], time.monotonic() + args.seconds
    for i in range(args.n + 5):
        t0 = time.perf_counter()
        pol.predict(obs1, pol.noise([i], steps), steps)
        if i >= 5:
            bare.append(time.perf_counter() - t0)
        if time.monotonic() > t_end:
            break
    del pol
    lat_ref = openpi_style_latency(bundle, steps, args.n, args.seconds, threads)

    path = f"/v1/models/{bundle.name}/predict"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        srv = server(bundle, tmp, batching=True, zenoh=True, threads=threads)
        hop = server(bundle, tmp, batching=True, zenoh=False, threads=threads, inline=False)
        others = [
            hop,
            server(bundle, tmp, batching=True, zenoh=False, threads=threads, uvicorn_args=PURE_PYTHON_UVICORN),
        ]
        if args.baseline:
            others.append(server(bundle, tmp, batching=True, zenoh=False, threads=threads, checkout=args.baseline))
        try:
            lat_http, lat_hop, lat_h11, *rest = latency_http(
                [srv.port, *(o.port for o in others)], path, bundle, steps, args.n, args.seconds
            )
            lat_base = rest[0] if rest else None
            lat_ws_hop = latency_ws(
                f"ws://127.0.0.1:{hop.port}/v1/models/{bundle.name}/ws", bundle, steps, args.n, args.seconds, True
            )
            for o in others:
                o.stop()
            lat_zenoh = latency_zenoh(srv.zenoh_port, bundle, steps, args.n, args.seconds)
            lat_ws = latency_ws(
                f"ws://127.0.0.1:{srv.port}/v1/models/{bundle.name}/ws",
                bundle,
                steps,
                args.n,
                args.seconds,
                full_request=True,
            )
            tp_on = {c: throughput(srv.port, path, bundle, steps, c, args.seconds) for c in (1, 4, 16)}
        finally:
            for o in others:
                o.stop()
            srv.stop()
        srv = server(bundle, tmp, batching=False, zenoh=False, threads=threads)
        try:
            tp_off = {c: throughput(srv.port, path, bundle, steps, c, args.seconds) for c in (1, 4, 16)}
        finally:
            srv.stop()

    b50, b99 = pct(bare)
    rows = []
    print("\nlatency per chunk at batch 1 (ms)           p50      p99     n   overhead p50 vs bare")
    print(f"  {'bare onnxruntime in-process':36s} {b50:8.2f} {b99:8.2f} {len(bare):5d}")
    rows.append(("latency", "bare onnxruntime in-process", b50, b99, len(bare), ""))
    for name, lat in (
        ("HTTP (msgpack, keep-alive)", lat_http),
        ("HTTP, lone requests via the batcher", lat_hop),
        ("HTTP on uvicorn's h11 + asyncio", lat_h11),
        *([("HTTP, the --baseline checkout", lat_base)] if lat_base else []),
        ("Zenoh (query, tcp loopback)", lat_zenoh),
        ("our WebSocket (openpi protocol)", lat_ws),
        ("our WebSocket, via the batcher", lat_ws_hop),
        ("openpi-style reference server", lat_ref),
    ):
        p50, p99 = pct(lat)
        print(f"  {name:36s} {p50:8.2f} {p99:8.2f} {len(lat):5d}   {p50 - b50:+8.2f}")
        rows.append(("latency", name, p50, p99, len(lat), p50 - b50))
    print("\nthroughput over HTTP (chunks/s)   batching on   batching off")
    for c in (1, 4, 16):
        (on, e1), (off, e2) = tp_on[c], tp_off[c]
        err = f"   errors: {(e1 + e2)[:2]}" if e1 or e2 else ""
        print(f"  {c:2d} concurrent clients       {on:10.1f}   {off:12.1f}{err}")
        rows.append(("throughput", f"{c} clients, batching on / off (chunks/s)", on, off, c, ""))
    if args.csv:
        fields = ["kind", "path", "p50_ms_or_on", "p99_ms_or_off", "n", "overhead_p50_ms"]
        write_csv_rows([dict(zip(fields, r)) for r in rows], args.csv)
        print(f"wrote {args.csv}")


if __name__ == "__main__":
    main()
