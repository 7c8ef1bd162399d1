"""Server memory under a hostile Zenoh peer: the same corpus of bad queries and observations, repeated.

    python -m bench.zenoh_hostile [--repeats 5] [--bundle DIR] [--oversized MB]

One ``uvicorn server.app:app`` subprocess (HTTP + Zenoh on tcp/127.0.0.1) serves the bundle (default: the embedded
one); a peer sends ``devkit.zenoh_hostile.corpus`` as queries and as streamed observations, ``--repeats`` times, and
the server's RSS is read after each repeat. Prints a table; memory has levelled off when the last repeat adds a
small fraction of what the first added. ``--oversized MB`` then sends one payload of that size as a query and as
an observation (far above the message cap: the link drops it) and prints the server's peak and settled RSS.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from client.protocol import ModelInfo
from devkit.servers import default_bundle_dir, serving
from devkit.zenoh_hostile import HostilePeer, corpus, repeats, rss_mb
from server.bundle import read_bundle


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.zenoh_hostile", description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--bundle", type=Path, default=None, help="a bundle directory (default: the embedded one)")
    p.add_argument("--oversized", type=int, default=0, metavar="MB", help="then one payload of MB megabytes")
    a = p.parse_args(argv)
    bundle_dir = a.bundle or default_bundle_dir()
    info = ModelInfo.from_info(read_bundle(bundle_dir).public_info())
    n = len(corpus(info))
    print(f"{bundle_dir}: {n} payloads, each sent as a query and as an observation, {a.repeats} repeats")
    with serving(bundle_dir) as srv:
        peer = HostilePeer(srv.zenoh_endpoint, "dpag", info.name)
        try:
            rows = list(repeats(peer, info, srv.proc.pid, a.repeats))
            if a.oversized:
                oversized = send_oversized(peer, srv.proc.pid, a.oversized)
        finally:
            peer.close()
    base = rows[0][1]
    first = rows[1][1] - base
    print(f"\n{'repeat':>6} {'RSS MB':>8} {'added MB':>9} {'of first':>9} {'answered':>9} {'silent':>7} {'s':>6}")
    print(f"{0:>6} {base:>8.1f}")
    prev = base
    for k, rss, r in rows[1:]:
        added = rss - prev
        print(
            f"{k:>6} {rss:>8.1f} {added:>9.1f} {added / first if first else float('nan'):>8.1%} "
            f"{r.answered:>9} {r.silent:>7} {r.seconds:>6.1f}"
        )
        prev = rss
    if a.oversized:
        before, peak, after, answered = oversized
        print(f"\none {a.oversized} MB payload: RSS {before:.1f} MB -> peak {peak:.1f} -> {after:.1f} MB 2 s later; ")
        print(f"answered {answered} of 2 (a query and an observation)")
    return 0


def send_oversized(peer: HostilePeer, pid: int, mb: int) -> tuple[float, float, float, int]:
    """(RSS before, peak, 2 s after, answers) around one ``mb`` MB payload sent as a query and an observation."""
    payload = bytes(mb * 2**20)
    before, peak, done = rss_mb(pid), [0.0], threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], rss_mb(pid))
            time.sleep(0.01)

    sampler = threading.Thread(target=sample)
    sampler.start()
    answered = peer.send([payload], ["oversized"]).answered
    time.sleep(2.0)
    done.set()
    sampler.join()
    return before, peak[0], rss_mb(pid), answered


if __name__ == "__main__":
    raise SystemExit(main())
