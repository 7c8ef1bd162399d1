"""Per-chunk latency and throughput of the policy server, beside an openpi-style reference (prints, no asserts).

    python -m bench.serve_latency [BUNDLE_DIR | --tiny] [--runs 5] [--n 200] [--seconds 2] [--steps N]
                                  [--hold-core] [--baseline DIR] [--csv OUT]

BUNDLE_DIR defaults to the embedded default bundle (server/default_models/<name>/<version>); ``--tiny`` serves the
hand-built bundle of devkit/tiny_bundle.py, whose inference is nearly free.  In one run:
* latency p50/p99 at batch 1, every path interleaved request by request (so a change in the machine's load hits
  them alike), each server in its own process: bare onnxruntime in-process (OrtPolicy.predict with per-seed
  noise); a real `uvicorn server.app:app` over HTTP (msgpack, kept-alive connection), Zenoh (a querier on
  tcp/127.0.0.1) and our WebSocket; one on
  uvicorn's pure-Python h11 + asyncio (what httptools + uvloop buy); a --baseline checkout's server; and an
  openpi-style WebSocket server (bench/openpi_style_server.py, same OrtPolicy). Each path's overhead is its p50
  over the same run's bare p50; ``--runs`` repeats the interleaved measurement and the summary gives the median
  over runs and their spread;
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
from contextlib import ExitStack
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
) -> LocalServer:
    """`uvicorn server.app:app` on a models dir holding only this bundle, started and ready."""
    models = tmp / ("models-b" if batching else "models-nb")
    dst = models / bundle.name / bundle.version
    if not dst.exists():
        shutil.copytree(bundle.path, dst)
    env = {
        "DPAG_ORT_INTRA_THREADS": str(threads),
        "DPAG_QUEUE_CAPACITY": "256",
        "DPAG_MAX_BATCH_SIZE": "16" if batching else "1",
        "DPAG_MAX_QUEUE_DELAY_MS": "2" if batching else "0",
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


def http_round_trip(stack: ExitStack, port: int, path: str, bundle, steps: int):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    stack.callback(conn.close)
    obs = request_obs(bundle)

    def one(i: int) -> None:
        wire.unpackb(http_predict(conn, path, wire.packb({"obs": obs, "seed": i, "num_inference_steps": steps})))

    return one


def zenoh_round_trip(stack: ExitStack, zport: int, bundle, steps: int):
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{zport}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    z = stack.enter_context(zenoh.open(cfg))
    q = z.declare_querier(f"dpag/models/{bundle.name}/predict", timeout=30)
    stack.callback(q.undeclare)
    deadline = time.monotonic() + 10
    while not q.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    obs = request_obs(bundle)

    def one(i: int) -> None:
        replies = list(q.get(payload=wire.packb({"obs": obs, "seed": i, "num_inference_steps": steps})))
        if not replies or replies[0].ok is None:
            raise RuntimeError("zenoh predict failed")
        wire.unpackb(replies[0].ok.payload.to_bytes())

    return one


def ws_round_trip(stack: ExitStack, uri: str, bundle, steps: int, full_request: bool, wait_s: float = 0.0):
    """Our server takes a full request (seed, steps); the openpi-style reference takes the bare observation dict,
    as openpi-client sends it. ``wait_s``: how long to retry the connection while the server starts."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + wait_s
    while True:
        try:
            ws = stack.enter_context(connect(uri, compression=None, max_size=None))
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    wire.unpackb(ws.recv())  # the model info sent on connect
    obs = request_obs(bundle)

    def one(i: int) -> None:
        ws.send(wire.packb({"obs": obs, "seed": i, "num_inference_steps": steps} if full_request else obs))
        reply = ws.recv()
        if isinstance(reply, str):
            raise RuntimeError(f"websocket predict failed: {reply[:200]}")
        wire.unpackb(reply)

    return one


def openpi_style_server(stack: ExitStack, bundle, threads: int) -> int:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.openpi_style_server", str(bundle.path), str(port), "--threads", str(threads)],
        cwd=REPO,
    )

    def stop() -> None:
        proc.terminate()
        proc.wait(10)

    stack.callback(stop)
    return port


def interleaved(paths: dict, n: int, seconds: float) -> dict[str, list[float]]:
    """Round trips over every path in turn, request by request, after 5 warm-up rounds; seconds per path."""
    lat: dict[str, list[float]] = {name: [] for name in paths}
    t_end = time.monotonic() + seconds * len(paths)
    for i in range(n + 5):
        for name, one in paths.items():
            t0 = time.perf_counter()
            one(i)
            if i >= 5:
                lat[name].append(time.perf_counter() - t0)
        if time.monotonic() > t_end:
            break
    return lat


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
    ap.add_argument("--runs", type=int, default=5, help="interleaved latency measurements; the summary is their median")
    ap.add_argument("--n", type=int, default=200, help="latency samples per path (bounded also by --seconds)")
    ap.add_argument("--seconds", type=float, default=2.0, help="time bound of each latency path / throughput cell")
    ap.add_argument("--steps", type=int, default=None, help="num_inference_steps (default: the bundle's default)")
    ap.add_argument("--threads", type=int, default=None, help="ORT intra-op threads (default: server default)")
    ap.add_argument(
        "--hold-core",
        action="store_true",
        help="measure while another process spins on one core, as a robot's computer or a shared server is rarely idle",
    )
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

    def bare(i: int) -> None:
        pol.predict(obs1, pol.noise([i], steps), steps)

    path = f"/v1/models/{bundle.name}/predict"
    runs: list[dict[str, list[float]]] = []
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        tmp = Path(tmp)
        ref_port = openpi_style_server(stack, bundle, threads)
        if args.hold_core:
            spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            stack.callback(spinner.wait, 10)
            stack.callback(spinner.terminate)
        srv = server(bundle, tmp, batching=True, zenoh=True, threads=threads)
        stack.callback(srv.stop)
        servers = {
            "h11": server(bundle, tmp, batching=True, zenoh=False, threads=threads, uvicorn_args=PURE_PYTHON_UVICORN),
        }
        if args.baseline:
            servers["baseline"] = server(
                bundle, tmp, batching=True, zenoh=False, threads=threads, checkout=args.baseline
            )
        for o in servers.values():
            stack.callback(o.stop)
        ws = f"/v1/models/{bundle.name}/ws"
        paths = {
            "bare onnxruntime in-process": bare,
            "HTTP (msgpack, keep-alive)": http_round_trip(stack, srv.port, path, bundle, steps),
            "HTTP on uvicorn's h11 + asyncio": http_round_trip(stack, servers["h11"].port, path, bundle, steps),
            **(
                {"HTTP, the --baseline checkout": http_round_trip(stack, servers["baseline"].port, path, bundle, steps)}
                if args.baseline
                else {}
            ),
            "Zenoh (query, tcp loopback)": zenoh_round_trip(stack, srv.zenoh_port, bundle, steps),
            "our WebSocket (openpi protocol)": ws_round_trip(
                stack, f"ws://127.0.0.1:{srv.port}{ws}", bundle, steps, True
            ),
            "openpi-style reference server": ws_round_trip(
                stack, f"ws://127.0.0.1:{ref_port}", bundle, steps, False, wait_s=60
            ),
        }
        for _ in range(args.runs):
            runs.append(interleaved(paths, args.n, args.seconds))
        tp_on = {c: throughput(srv.port, path, bundle, steps, c, args.seconds) for c in (1, 4, 16)}
    with tempfile.TemporaryDirectory() as tmp:
        srv = server(bundle, Path(tmp), batching=False, zenoh=False, threads=threads)
        try:
            tp_off = {c: throughput(srv.port, path, bundle, steps, c, args.seconds) for c in (1, 4, 16)}
        finally:
            srv.stop()

    rows = []
    for r, lat in enumerate(runs):
        b50 = pct(lat["bare onnxruntime in-process"])[0]
        for name, xs in lat.items():
            p50, p99 = pct(xs)
            rows.append(("latency", name, p50, p99, len(xs), p50 - b50, r))
    held = ", another process spinning on one core" if args.hold_core else ""
    print(f"\nlatency per chunk at batch 1 (ms), {len(runs)} interleaved runs{held}: median over runs [min, max]")
    print(f"  {'path':36s} {'p50':>22s} {'p99':>8s} {'overhead p50 vs bare':>26s}")
    for name in paths:
        mine = [row for row in rows if row[1] == name]
        p50s, p99s, over = ([row[k] for row in mine] for k in (2, 3, 5))
        spread = f"{np.median(p50s):7.2f} [{min(p50s):.2f}, {max(p50s):.2f}]"
        extra = "" if name.startswith("bare") else f"{np.median(over):+7.2f} [{min(over):+.2f}, {max(over):+.2f}]"
        print(f"  {name:36s} {spread:>22s} {np.median(p99s):8.2f} {extra:>26s}")
    print("\nthroughput over HTTP (chunks/s)   batching on   batching off")
    for c in (1, 4, 16):
        (on, e1), (off, e2) = tp_on[c], tp_off[c]
        err = f"   errors: {(e1 + e2)[:2]}" if e1 or e2 else ""
        print(f"  {c:2d} concurrent clients       {on:10.1f}   {off:12.1f}{err}")
        rows.append(("throughput", f"{c} clients, batching on / off (chunks/s)", on, off, c, "", ""))
    if args.csv:
        fields = ["kind", "path", "p50_ms_or_on", "p99_ms_or_off", "n", "overhead_p50_ms", "run"]
        write_csv_rows([dict(zip(fields, r)) for r in rows], args.csv)
        print(f"wrote {args.csv}")


if __name__ == "__main__":
    main()
