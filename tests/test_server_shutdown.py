"""A real `uvicorn server.app:app` subprocess with Zenoh on stops cleanly within 5 s of SIGTERM, under load."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import httpx
import zenoh

from client import wire
from devkit.server_harness import REPO, free_port, zenoh_config
from devkit.servers import request_obs
from server.bundle import read_bundle


def test_sigterm_under_load_with_zenoh_exits_cleanly_within_5s(models_dir, tmp_path):
    bundle = read_bundle(next(next(models_dir.iterdir()).iterdir()))
    port, zport = free_port(), free_port()
    cfg = zenoh_config(tmp_path / "server.json5", listen=[f"tcp/127.0.0.1:{zport}"])
    ccfg = zenoh_config(tmp_path / "client.json5", connect=[f"tcp/127.0.0.1:{zport}"])
    env = {
        **os.environ,
        "DPAG_MODELS_DIR": str(models_dir),
        "DPAG_ZENOH": "1",
        "DPAG_ZENOH_CONFIG": str(cfg),
        "DPAG_ZENOH_PREFIX": "dpagstop",
        "DPAG_ORT_INTRA_THREADS": "1",
        "DPAG_LOG_LEVEL": "info",
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "server.app:app", "--host", "127.0.0.1", "--port", str(port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    statuses: list = []
    stop = threading.Event()
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "server did not become ready"
            time.sleep(0.1)
        body = wire.packb({"obs": request_obs(bundle), "num_inference_steps": bundle.max_steps})

        def http_load():
            with httpx.Client(base_url=url, timeout=10) as c:
                for _ in range(500):
                    if stop.is_set():
                        return
                    try:
                        statuses.append(
                            c.post(
                                "/v1/predict", content=body, headers={"content-type": "application/msgpack"}
                            ).status_code
                        )
                    except httpx.HTTPError:
                        return  # the server closed its socket: expected once it is stopping

        def zenoh_load(z):
            for _ in range(500):
                if stop.is_set():
                    return
                for r in z.get(f"dpagstop/models/{bundle.name}/predict", payload=body, timeout=3):
                    if r.ok is not None:
                        statuses.append(200)
                    else:
                        statuses.append(wire.unpackb(r.err.payload.to_bytes())["error"]["detail"]["status"])

        with zenoh.open(zenoh.Config.from_file(str(ccfg))) as z:
            threads = [threading.Thread(target=http_load) for _ in range(2)] + [
                threading.Thread(target=zenoh_load, args=(z,))
            ]
            for t in threads:
                t.start()
            while len(statuses) < 4:
                time.sleep(0.01)
            proc.send_signal(signal.SIGTERM)
            t0 = time.monotonic()
            rc = proc.wait(timeout=5)  # the requirement: gone within 5 s of SIGTERM
            stopped_after = time.monotonic() - t0
            stop.set()
            for t in threads:
                t.join(10)
        out = proc.stdout.read()
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # uvicorn re-raises the signal after a clean shutdown, so the exit status is "killed by SIGTERM" (or 0)
    assert rc in (0, -signal.SIGTERM), out
    assert "dpag server stopped" in out and "Traceback" not in out, out
    assert set(statuses) <= {200, 503}, statuses
    assert statuses.count(200) >= 4
    print(f"stopped {stopped_after:.2f} s after SIGTERM")
