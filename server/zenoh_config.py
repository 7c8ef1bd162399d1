"""The server's Zenoh session config (DESIGN.md §6): what it listens on, its message cap, and who may reach it.

* The built-in config (no ``DPAG_ZENOH_CONFIG``) is a peer on ``tcp/127.0.0.1:7447`` with multicast scouting off.
* Whatever the config file says, one Zenoh message is capped at twice the body limit, so that a huge payload is
  dropped by the link before Python sees it (``DPAG_MAX_BODY_BYTES`` is the one knob for both).
* A config that listens where other hosts can reach it (not loopback) must authenticate its peers: user/password
  (``transport.auth.usrpwd.dictionary_file``) or mutual TLS (``tls/`` or ``quic/`` endpoints only, with
  ``transport.link.tls.enable_mtls``). Otherwise the server refuses to start, unless
  ``DPAG_ZENOH_ALLOW_UNAUTHENTICATED=1`` says that an open endpoint is intended.

``python -m server.zenoh_config --listen tcp/0.0.0.0:7447 --out FILE`` writes the built-in config with other
endpoints (the Docker image's ``/etc/dpag/zenoh.json5``), so the image and the server share one definition.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from client.protocol import DEFAULT_ZENOH_ENDPOINT
from server.config import Settings

if TYPE_CHECKING:
    import zenoh

#: schemes whose links can carry mutual TLS (client certificates checked against root_ca_certificate)
TLS_SCHEMES = ("tls", "quic")


def message_cap(settings: Settings) -> int:
    """Transport-level cap on one Zenoh message: twice the body limit."""
    return 2 * settings.max_body_bytes


def usrpwd(dictionary_file: Path) -> dict:
    """Zenoh's user/password authentication from a dictionary file (one ``user:password`` a line): peers must
    present one of its pairs, and the server presents the first when it connects out."""
    lines = [ln.strip() for ln in Path(dictionary_file).read_text().splitlines() if ln.strip()]
    user, sep, password = (lines[0] if lines else "").partition(":")
    if not (user and sep and password):
        raise ValueError(f"{dictionary_file}: a Zenoh usrpwd dictionary needs 'user:password' lines")
    return {"user": user, "password": password, "dictionary_file": str(Path(dictionary_file).resolve())}


def builtin_config(settings: Settings, listen: list[str] | None = None, users: Path | None = None) -> dict:
    """The server's own config as JSON: a peer on ``listen`` (default the loopback endpoint), no multicast
    scouting, the message cap, and with ``users`` (a usrpwd dictionary file) user/password authentication."""
    transport: dict = {"link": {"rx": {"max_message_size": message_cap(settings)}}}
    if users is not None:
        transport["auth"] = {"usrpwd": usrpwd(users)}
    return {
        "mode": "peer",
        "listen": {"endpoints": list(listen or [DEFAULT_ZENOH_ENDPOINT])},
        "scouting": {"multicast": {"enabled": False}},
        "transport": transport,
    }


def make_config(settings: Settings) -> zenoh.Config:
    """The session config: the file named by ``DPAG_ZENOH_CONFIG`` (else the built-in one), its message cap
    lowered to :func:`message_cap` where it is larger or unset."""
    import zenoh

    if settings.zenoh_config is None:
        return zenoh.Config.from_json5(json.dumps(builtin_config(settings)))
    cfg = zenoh.Config.from_file(str(settings.zenoh_config))
    if int(cfg.get_json("transport/link/rx/max_message_size")) > message_cap(settings):
        cfg.insert_json5("transport/link/rx/max_message_size", str(message_cap(settings)))
    return cfg


@dataclass(frozen=True)
class Access:
    """Who can reach a session: the listen endpoints other hosts can reach, and how peers authenticate."""

    exposed: tuple[str, ...]
    authentication: str | None  # "usrpwd", "mutual TLS" or None

    @property
    def open_to_the_network(self) -> bool:
        return bool(self.exposed) and self.authentication is None


def _host(endpoint: str) -> tuple[str, str]:
    """``tcp/[::1]:7447#iface=lo`` -> ("tcp", "::1")."""
    scheme, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return scheme, host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    scheme, host = _host(endpoint)
    if scheme.startswith("unixsock") or host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name or an interface: reachable from elsewhere as far as we can tell


def listen_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints a session with this config listens on (Zenoh's per-mode defaults included)."""
    mode = json.loads(cfg.get_json("mode")) or "peer"
    listen = json.loads(cfg.get_json("listen/endpoints"))
    if isinstance(listen, dict):
        listen = listen.get(mode) or []
    return [] if mode == "client" else list(listen)


def access(cfg: zenoh.Config) -> Access:
    exposed = tuple(e for e in listen_endpoints(cfg) if not is_loopback(e))
    usrpwd = json.loads(cfg.get_json("transport/auth/usrpwd"))
    mtls = json.loads(cfg.get_json("transport/link/tls/enable_mtls"))
    if usrpwd.get("dictionary_file"):
        auth = "usrpwd"
    elif mtls and exposed and all(_host(e)[0] in TLS_SCHEMES for e in exposed):
        auth = "mutual TLS"
    else:
        auth = None
    return Access(exposed, auth)


def refusal(settings: Settings, acc: Access, where: str | None = None) -> str | None:
    """The one line a server (or a router: ``where`` names its config) stops with when its Zenoh endpoint would be
    open to the network, else None."""
    if not acc.open_to_the_network or settings.zenoh_allow_unauthenticated:
        return None
    if where is None:
        where = f"DPAG_ZENOH_CONFIG={settings.zenoh_config}" if settings.zenoh_config else "the built-in Zenoh config"
    return (
        f"refusing to open Zenoh: {where} listens on {', '.join(acc.exposed)}, reachable from other hosts, with no "
        "authentication; set transport.auth.usrpwd.dictionary_file, or tls/ endpoints with "
        "transport.link.tls.enable_mtls, in that config, or DPAG_ZENOH_ALLOW_UNAUTHENTICATED=1 to serve it open"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m server.zenoh_config", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", action="append", required=True, help="a listen endpoint (repeatable)")
    p.add_argument("--out", required=True, help="the JSON5 file to write")
    p.add_argument(
        "--usrpwd",
        type=Path,
        default=None,
        metavar="FILE",
        help="require user/password authentication: FILE has one user:password a line (the server uses the first)",
    )
    a = p.parse_args(argv)
    try:
        cfg = builtin_config(Settings.from_env(), a.listen, a.usrpwd)
    except (OSError, ValueError) as e:
        p.error(str(e))
    Path(a.out).write_text(json.dumps(cfg, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
