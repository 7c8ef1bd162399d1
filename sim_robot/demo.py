"""The whole product in one command (`make demo`): serve the embedded default bundle, drive the simulated UR5
through it over HTTP and over Zenoh, print both tables, stop the server.

    python -m sim_robot.demo [--episodes 3] [--task TASK] [--models-dir DIR]

The server is a real `uvicorn server.app:app` subprocess on 127.0.0.1 (HTTP on a free port, Zenoh peer on
tcp/127.0.0.1:<another free port>, multicast scouting off); the robot side is `python -m sim_robot.run`.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from client import PolicyClient, PolicyUnavailable
from sim_robot import run as run_cli

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODELS = REPO / "server" / "default_models"


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class ServerProcess:
    """``uvicorn server.app:app`` on 127.0.0.1:<port>, Zenoh peer listening on tcp/127.0.0.1:<zenoh_port>."""

    def __init__(self, models_dir: Path, workdir: Path, env: dict | None = None, zenoh: bool = True):
        self.models_dir = models_dir
        self.port = free_port()
        self.zenoh_port = free_port() if zenoh else None
        self.workdir = workdir
        self.log_path = workdir / f"server-{self.port}.log"
        self.env = {
            **os.environ,
            "DPAG_MODELS_DIR": str(models_dir),
            "DPAG_ORT_INTRA_THREADS": "1",
            "DPAG_LOG_LEVEL": "warning",
            **(env or {}),
        }
        if zenoh:
            cfg = workdir / f"zenoh-{self.zenoh_port}.json5"
            cfg.write_text(
                json.dumps(
                    {
                        "mode": "peer",
                        "listen": {"endpoints": [f"tcp/127.0.0.1:{self.zenoh_port}"]},
                        "scouting": {"multicast": {"enabled": False}},
                    }
                )
            )
            self.env.update(DPAG_ZENOH="1", DPAG_ZENOH_CONFIG=str(cfg))
        self.proc: subprocess.Popen | None = None
        self.url = f"http://127.0.0.1:{self.port}"

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start(self) -> ServerProcess:
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "server.app:app",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ],
            cwd=REPO,
            env=self.env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        return self

    def wait_ready(self, timeout_s: float = 90.0) -> ServerProcess:
        c = PolicyClient(self.url, timeout_s=2.0, max_retries=0)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
                try:
                    if c.health()["ready"]:
                        return self
                except PolicyUnavailable:
                    pass
                time.sleep(0.1)
        finally:
            c.close()
        raise RuntimeError(f"server not ready within {timeout_s} s:\n{self.log()}")

    def kill(self) -> None:
        """A crash: SIGKILL, no draining."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.kill()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else ""

    def requests_total(self, transport: str | None = None, status: str | None = None) -> float:
        """Sum of dpag_requests_total over the samples matching transport/status, from GET /metrics."""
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=3, help="episodes per transport")
    p.add_argument("--task", default=None, help="default: the task the served model was trained on")
    p.add_argument("--models-dir", type=Path, default=Path(os.environ.get("DPAG_MODELS_DIR", DEFAULT_MODELS)))
    p.add_argument(
        "--seed",
        type=int,
        default=1000,
        help="first episode seed (the embedded model's demonstrations used seeds below 1000)",
    )
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dpag-demo-") as tmp:
        print(f"starting uvicorn server.app:app on {a.models_dir} (HTTP + Zenoh on 127.0.0.1) ...", flush=True)
        server = ServerProcess(a.models_dir, Path(tmp)).start()
        try:
            server.wait_ready()
            info = PolicyClient(server.url, timeout_s=5.0)
            try:
                models = info.info()["models"]
            finally:
                info.close()
            task = a.task or models[0].get("training", {}).get("task")
            print(
                f"server ready at {server.url}, Zenoh at {server.zenoh_endpoint}; serving "
                f"{', '.join(m['name'] + '/' + m['version'] for m in models)}; task {task}\n",
                flush=True,
            )
            rc, wins = 0, {}
            for transport in ("http", "zenoh"):
                print(
                    f"=== {transport.upper()}: {a.episodes} closed-loop UR5 episodes (held-out seeds "
                    f"{a.seed}..{a.seed + a.episodes - 1}) ===",
                    flush=True,
                )
                out = Path(tmp) / f"{transport}.json"
                rc |= run_cli.main(
                    [
                        "--server",
                        server.url,
                        "--transport",
                        transport,
                        "--task",
                        task,
                        "--episodes",
                        str(a.episodes),
                        "--seed",
                        str(a.seed),
                        "--zenoh-connect",
                        server.zenoh_endpoint,
                        "--json",
                        str(out),
                    ]
                )
                if out.exists():
                    wins[transport] = sum(bool(e["success"]) for e in json.loads(out.read_text())["episodes"])
                print(flush=True)
            print("success: " + ", ".join(f"{t.upper()} {w}/{a.episodes}" for t, w in wins.items()), flush=True)
            return rc
        finally:
            server.stop()
            print(f"server stopped (exit code {server.proc.returncode})")


if __name__ == "__main__":
    sys.exit(main())
