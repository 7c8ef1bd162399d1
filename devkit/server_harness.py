"""Helpers for the server tests: a real uvicorn server in a thread, a bundle copier, obs makers, Zenoh configs."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import uvicorn

from client import wire
from server.app import create_app
from server.bundle import read_bundle, write_bundle
from server.config import Settings
from server.launch import free_port

REPO = Path(__file__).resolve().parents[1]


def copy_bundle(src: Path, models_dir: Path, version: str | None = None) -> Path:
    """Re-write bundle ``src`` into ``models_dir/<name>/<version>`` (the source's version unless given)."""
    b = read_bundle(src)
    meta = dict(b.meta)
    meta.pop("files")
    meta["version"] = version or b.version
    files = {f: b.path / f for f in b.meta["files"]}
    return write_bundle(Path(models_dir) / b.name / meta["version"], meta, files)


def zenoh_config(path: Path, *, listen=(), connect=(), extra: dict | None = None) -> Path:
    cfg = {
        "mode": "peer",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
    }
    if extra:
        cfg.update(extra)
    path.write_text(json.dumps(cfg, indent=2))
    return path


def query(session, key: str, payload: bytes, timeout: float = 10.0):
    """-> ("ok" | "err", decoded payload) of the first reply, or None when nothing answered."""
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            return "ok", wire.unpackb(r.ok.payload.to_bytes())
        return "err", wire.unpackb(r.err.payload.to_bytes())
    return None


def query_once_declared(session, key: str, payload: bytes, timeout: float = 10.0):
    """`query`, repeated until a queryable answers: a new declaration reaches a peer asynchronously, and
    until it does a get has no route and returns no reply at once."""
    deadline = time.monotonic() + timeout
    while (answer := query(session, key, payload)) is None:
        assert time.monotonic() < deadline, f"no queryable answered on {key}"
        time.sleep(0.02)
    return answer


class ServerThread:
    """``with ServerThread(settings) as srv:`` a real uvicorn server on 127.0.0.1:<free port>; ``srv.url``,
    ``srv.app``."""

    def __init__(self, settings: Settings):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.app = create_app(settings)
        cfg = uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on")
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ServerThread:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(15)

    @property
    def registry(self):
        return self.app.state.registry

    def batcher(self, name: str):
        return self.registry.entries[name].batcher
