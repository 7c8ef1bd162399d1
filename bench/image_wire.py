"""An image policy on the wire: bytes per request and round trip, raw uint8 frames against JPEG, on every transport.

    python -m bench.image_wire BUNDLE_DIR [--n 100] [--quality 90 50]

One ``uvicorn server.app:app`` subprocess (HTTP, Zenoh on tcp/127.0.0.1, the WebSocket) serves the bundle. Requests
carry camera frames rendered by the task's own cameras (``sim_robot``), raw and JPEG-encoded at each ``--quality``;
the encodings and transports are interleaved request by request, so the machine's state hits all of them alike.
Prints bytes per request, the robot's JPEG encoding time, and round-trip p50 / p99 (encoding included). Bounded by
``--n`` requests per row.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from pathlib import Path

import numpy as np

from client import PolicyClient, ZenohPolicyClient, jpeg, wire
from client.protocol import ModelInfo, build_request
from devkit.servers import serving
from server.bundle import read_bundle


def camera_obs(info: ModelInfo, task: str, n: int) -> list[dict]:
    """``n`` observations from an expert episode of ``task``, with frames at the model's size."""
    import sim_robot
    from sim_robot.rollout import Episode

    images = [k for k, s in info.obs_spec.items() if s.image]
    env = sim_robot.make(task, images=True, image_size=info.obs_spec[images[0]].shape[0])
    ep = Episode(env, seed=1000, n_obs_steps=info.n_obs_steps)
    expert, out = env.make_expert(1000), []
    while len(out) < n:
        out.append({k: v for k, v in ep.obs_stack().items() if k in info.obs_spec})
        if ep.tick(expert.act(ep.obs)):
            ep = Episode(env, seed=1000 + len(out), n_obs_steps=info.n_obs_steps)
            expert = env.make_expert(1000 + len(out))
    env.close()
    return out


class WebSocketPolicy:
    """The openpi-compatible WebSocket as a predict(obs) -> actions client (what openpi-client sends)."""

    def __init__(self, url: str):
        from websockets.sync.client import connect

        self.ws = connect(url.replace("http", "ws") + "/", compression=None, max_size=None).__enter__()
        self.ws.recv()  # the model info

    def predict(self, obs: dict, quality: int | None) -> np.ndarray:
        sent = obs if quality is None else jpeg.compress(obs, quality)
        self.ws.send(wire.packb(build_request(sent)))
        reply = self.ws.recv()
        if isinstance(reply, str):
            raise RuntimeError(reply[:300])
        return wire.unpackb(reply)["actions"]

    def close(self) -> None:
        self.ws.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.image_wire", description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("--n", type=int, default=100, help="requests per transport and encoding")
    p.add_argument("--quality", type=int, nargs="+", default=[90, 50])
    p.add_argument("--csv", default=None, help="write the table to this CSV")
    a = p.parse_args(argv)
    bundle = read_bundle(a.bundle)
    info = ModelInfo.from_info(bundle.public_info())
    obs = camera_obs(info, bundle.meta["training"]["task"], a.n)
    encodings = [None, *a.quality]
    label = {q: "raw uint8" if q is None else f"JPEG q{q}" for q in encodings}
    size = {q: len(wire.packb(build_request(o if q is None else jpeg.compress(o, q)))) for q, o in
            ((q, obs[0]) for q in encodings)}  # fmt: skip
    enc_ms = {}
    for q in a.quality:
        t0 = time.perf_counter()
        for o in obs[:20]:
            jpeg.compress(o, q)
        enc_ms[q] = (time.perf_counter() - t0) / 20 * 1e3
    with serving(a.bundle) as srv:
        clients = {
            "HTTP": {q: PolicyClient(srv.url, timeout_s=30, jpeg_quality=q) for q in encodings},
            "Zenoh": {
                q: ZenohPolicyClient(bundle.name, connect=[srv.zenoh_endpoint], timeout_s=30, jpeg_quality=q)
                for q in encodings
            },
        }
        ws = WebSocketPolicy(srv.url)
        rtt = {(t, q): [] for t in ("HTTP", "Zenoh", "WebSocket") for q in encodings}
        for i in range(a.n):
            for q in encodings:
                for t in ("HTTP", "Zenoh", "WebSocket"):
                    t0 = time.perf_counter()
                    if t == "WebSocket":
                        ws.predict(obs[i], q)
                    else:
                        clients[t][q].predict(obs[i])
                    rtt[(t, q)].append(time.perf_counter() - t0)
        ws.close()
        for per in clients.values():
            for c in per.values():
                c.close()
    print(f"{bundle.name}/{bundle.version}: {a.n} requests per row, interleaved; frames from {info.obs_spec}")
    print(f"\n{'encoding':<10} {'bytes/request':>14} {'encode ms':>10}   " + "   ".join(
        f"{t + ' p50/p99 ms':>22}" for t in ("HTTP", "Zenoh", "WebSocket")))  # fmt: skip
    rows = []
    for q in encodings:
        cells, row = [], {"encoding": label[q], "bytes_per_request": size[q], "encode_ms": enc_ms.get(q, 0.0)}
        for t in ("HTTP", "Zenoh", "WebSocket"):
            ms = np.asarray(rtt[(t, q)]) * 1e3
            p50, p99 = statistics.median(ms), float(np.percentile(ms, 99))
            cells.append(f"{p50:>11.2f} / {p99:>7.2f}")
            row.update({f"{t}_p50_ms": round(p50, 2), f"{t}_p99_ms": round(p99, 2)})
        enc = "-" if q is None else f"{enc_ms[q]:.2f}"
        print(f"{label[q]:<10} {size[q]:>14,} {enc:>10}   " + "   ".join(f"{c:>22}" for c in cells))
        rows.append(row)
    if a.csv:
        with open(a.csv, "w", newline="") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {a.csv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
