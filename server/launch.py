"""The one way to run a local policy server as a child process: ``make demo``, the evaluations, the tests and the
benchmarks all start ``uvicorn server.app:app`` through :class:`LocalServer`.

Standard library only, and it imports nothing else from ``server/``: ``sim_robot`` and ``training`` may import
it (CONTRIBUTING.md, "Import rules") without pulling in FastAPI, onnxruntime or Zenoh. The server listens on
127.0.0.1 at a free port, Zenoh (when on) as a peer on ``tcp/127.0.0.1:<free port>`` with multicast scouting
off; its output goes to a log file.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalServer:
    """``python -m uvicorn server.app:app`` on 127.0.0.1:<free port> serving ``models_dir``.

    ``zenoh``: also a Zenoh peer listening on ``tcp/127.0.0.1:<free port>``, or with ``zenoh_connect`` a Zenoh client
    of those routers (listening on nothing); ``env``: more ``DPAG_*`` settings;
    ``uvicorn_args``: more uvicorn flags; ``checkout``: the source tree to run (another revision, for a baseline);
    ``log_path``: where its output goes (default ``workdir/server-<port>.log``).
    ``with LocalServer(...) as srv:`` starts it and waits until ``/readyz`` answers 200."""

    def __init__(
        self,
        models_dir: Path,
        workdir: Path,
        *,
        zenoh: bool = True,
        env: dict | None = None,
        uvicorn_args: tuple[str, ...] = (),
        checkout: Path = REPO,
        log_path: Path | None = None,
        zenoh_connect: tuple[str, ...] = (),
    ):
        self.models_dir = Path(models_dir)
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.zenoh_port = free_port() if zenoh and not zenoh_connect else None
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = Path(log_path) if log_path else self.workdir / f"server-{self.port}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.uvicorn_args = tuple(uvicorn_args)
        self.checkout = Path(checkout)
        self.env = {
            **os.environ,
            "DPAG_ORT_INTRA_THREADS": "1",
            "DPAG_LOG_LEVEL": "warning",
            **(env or {}),
            "DPAG_MODELS_DIR": str(self.models_dir),
            "DPAG_ZENOH": "0",
        }
        if zenoh:
            cfg = self.workdir / f"zenoh-{self.port}.json5"
            where = (
                {"mode": "client", "connect": {"endpoints": list(zenoh_connect)}}
                if zenoh_connect
                else {"mode": "peer", "listen": {"endpoints": [self.zenoh_endpoint]}}
            )
            cfg.write_text(json.dumps({**where, "scouting": {"multicast": {"enabled": False}}}))
            self.env.update(DPAG_ZENOH="1", DPAG_ZENOH_CONFIG=str(cfg))
        self.proc: subprocess.Popen | None = None

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self) -> LocalServer:
        """Start the process (again, after a stop or kill, on the same ports)."""
        cmd = [sys.executable, "-m", "uvicorn", "server.app:app", "--host", "127.0.0.1", "--port", str(self.port)]
        cmd += ["--log-level", "warning", *self.uvicorn_args]
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(cmd, cwd=self.checkout, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        return self

    def wait_ready(self, timeout_s: float = 120.0) -> LocalServer:
        """Return once ``GET /readyz`` answers 200; raise with the log's tail if the process exits or time runs out."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc is None or self.proc.poll() is not None:
                code = None if self.proc is None else self.proc.returncode
                raise RuntimeError(f"server exited with {code}:\n{self.log()}")
            try:
                with urllib.request.urlopen(self.url + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        return self
            except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready within {timeout_s:.0f} s:\n{self.log()}")

    def kill(self) -> None:
        """A crash: SIGKILL, no draining."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        """SIGTERM (uvicorn finishes the requests in flight, then the batch queues drain); SIGKILL after 20 s."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else ""

    def requests_total(self, transport: str | None = None, status: str | None = None) -> float:
        """Sum of ``dpag_requests_total`` over the samples matching transport/status, from ``GET /metrics``."""
        text = urllib.request.urlopen(self.url + "/metrics", timeout=5).read().decode()
        total = 0.0
        for m in re.finditer(r"^dpag_requests_total\{([^}]*)\} ([0-9.e+]+)$", text, re.M):
            labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
            if transport is not None and labels.get("transport") != transport:
                continue
            if status is not None and labels.get("status") != status:
                continue
            total += float(m.group(2))
        return total

    def __enter__(self) -> LocalServer:
        self.start()
        try:
            return self.wait_ready()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()
