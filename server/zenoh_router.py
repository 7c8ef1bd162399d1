"""``python -m server.zenoh_router``: a Zenoh router for a fleet (DESIGN.md §11), where ``zenohd`` is not installed.

Robots and server replicas connect to routers as Zenoh clients, and routers link to each other, so a robot needs
only its router's address. This is a Zenoh session in router mode, what ``zenohd`` runs without its plugins: it
reads the same standard JSON5 config (``--config``, e.g. ``deploy/zenoh/router.json5``), and ``--listen`` /
``--connect``, when given, replace its endpoints (a link to another router is a ``connect`` endpoint); with
neither a config nor ``--listen`` it listens on ``tcp/127.0.0.1:7447``, not on Zenoh's default of every address.
Multicast scouting is off unless the config turns it on. One message is capped at twice the body limit, as on the server
(``server.zenoh_config.message_cap``). A router that listens where other hosts reach it without authenticating
them is refused, as the server is (``DPAG_ZENOH_ALLOW_UNAUTHENTICATED=1`` to run it open). It runs until SIGINT
or SIGTERM and then closes its session.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from server import zenoh_config
from server.config import Settings


def router_config(config: Path | None, listen: list[str], connect: list[str], settings: Settings):
    """The router's ``zenoh.Config``: the file (or an empty config), in router mode, with the endpoints added."""
    import zenoh

    cfg = zenoh.Config.from_file(str(config)) if config else zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    if config is None:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    for key, endpoints in (("listen/endpoints", listen), ("connect/endpoints", connect)):
        if endpoints:
            cfg.insert_json5(key, json.dumps(list(endpoints)))
    cap = zenoh_config.message_cap(settings)
    if int(cfg.get_json("transport/link/rx/max_message_size")) > cap:
        cfg.insert_json5("transport/link/rx/max_message_size", str(cap))
    return cfg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m server.zenoh_router", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, help="a standard Zenoh JSON5 config file (zenohd's)")
    p.add_argument("--listen", action="append", default=[], help="a listen endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], help="another router's endpoint (repeatable)")
    a = p.parse_args(argv)
    if a.config is not None and not a.config.is_file():
        p.error(f"--config {a.config}: no such file")
    if a.config is None and not a.listen:
        a.listen = ["tcp/127.0.0.1:7447"]
    settings = Settings.from_env()
    import zenoh

    cfg = router_config(a.config, a.listen, a.connect, settings)
    where = f"the router's config {a.config}" if a.config else "the router's endpoints"
    if refused := zenoh_config.refusal(settings, zenoh_config.access(cfg), where):
        print(refused, file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(cfg)
    try:
        print(
            f"zenoh router {session.zid()} listening on {', '.join(zenoh_config.listen_endpoints(cfg))}; "
            f"linked to {', '.join(a.connect) or 'no other router'}",
            flush=True,
        )
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
