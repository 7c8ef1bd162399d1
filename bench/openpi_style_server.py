"""The reference for serving overhead: a WebSocket policy server built the way openpi's WebsocketPolicyServer is
(recv, unpack, infer, pack, send; nothing else: no validation, no batching, no metrics, no auth).

    python -m bench.openpi_style_server BUNDLE_DIR PORT [--threads N]

It serves the bundle with the same ``OrtPolicy`` as our server, sends the model info on connect, and answers each
observation dict (openpi's msgpack_numpy) with ``{"actions": ...}``. ``bench/serve_latency.py`` starts it in its
own process and measures it beside our transports.
"""

from __future__ import annotations

import argparse
import asyncio
from pathlib import Path

from websockets.asyncio.server import serve

from client import wire
from server.bundle import read_bundle
from server.runtime import OrtPolicy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", type=Path)
    p.add_argument("port", type=int)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    bundle = read_bundle(a.bundle)
    policy = OrtPolicy(bundle, intra_op_threads=a.threads)
    steps = bundle.default_steps
    seed = [0]

    async def handler(ws):
        await ws.send(wire.packb(bundle.public_info()))
        async for message in ws:
            obs = wire.unpackb(message)
            seed[0] += 1
            actions = policy.predict({k: v[None] for k, v in obs.items()}, policy.noise([seed[0]], steps), steps)[0]
            await ws.send(wire.packb({"actions": actions}))

    async def run():
        async with serve(handler, "127.0.0.1", a.port, compression=None, max_size=None):
            await asyncio.Future()

    asyncio.run(run())


if __name__ == "__main__":
    main()
