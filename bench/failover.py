"""One of two replicas dies under a 10 Hz robot: what the robot's loop sees (prints, asserts nothing).

    python -m bench.failover [BUNDLE_DIR] [--paths zenoh ray] [--kills 3] [--csv results/scaling/failover.csv]

For each kill, a fresh pair of replicas serves the bundle (default: the embedded default, 8-row chunks). A robot
runs an ``ActionChunker`` at 10 Hz through a failover client, while ``--load`` more clients send requests back to
back (so that the replica dies with requests in its queue); at the robot's 40th tick one replica is killed.

* ``zenoh``: two linked ``server.zenoh_router`` processes; the replicas are Zenoh clients of one, the robot of the
  other (``ZenohPolicyClient(failover=True)``); the killed process is started again, and "replacement" is the time
  from the kill until the new process has answered a request.
* ``ray``: a local Ray cluster, ``server.ray_app`` with two replicas behind Serve's proxy, the robot over HTTP
  (``PolicyClient(failover=True)``); the replica actor is killed, and "replacement" is the time until Serve
  reports two running replicas again.

Printed per kill: hold ticks, the longest gap between fresh chunks (ticks, and ms at 10 Hz), the gap around the
kill, requests resent, errors the loop saw, the replacement time.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from client import PolicyClient, ZenohPolicyClient
from devkit.fleet import (
    KillRun,
    ZenohRouter,
    drive_through_kill,
    kill_one_ray_replica,
    local_ray_serve,
    running_ray_replicas,
)
from devkit.servers import default_bundle_dir, request_obs
from server.bundle import read_bundle
from server.launch import LocalServer
from training.outputs import write_csv_rows

CONTROL_HZ = 10.0
TICKS, KILL_AT = 80, 40


def _one_step(bundle) -> dict:
    return {k: v[0] for k, v in request_obs(bundle, spread=0.05).items()}


@contextmanager
def background_load(make_client: Callable, n: int, bundle) -> Iterator[dict]:
    """``n`` failover clients sending back to back until the block ends; counts what they saw."""
    stop = threading.Event()
    seen = {"answered": 0, "failed": 0, "resent": 0}
    lock = threading.Lock()

    def loop() -> None:
        with make_client() as c:
            obs = request_obs(bundle, spread=0.05)
            while not stop.is_set():
                try:
                    c.predict(obs)
                    key = "answered"
                except Exception:  # noqa: BLE001 - counted: the caller saw it
                    key = "failed"
                with lock:
                    seen[key] += 1
            with lock:
                seen["resent"] += c.resent

    threads = [threading.Thread(target=loop, daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    try:
        yield seen
    finally:
        stop.set()
        for t in threads:
            t.join(30)


def _run(policy, bundle, kill) -> KillRun:
    return drive_through_kill(
        policy,
        _one_step(bundle),
        n_action_steps=bundle.n_action_steps,
        n_obs_steps=bundle.n_obs_steps,
        control_hz=CONTROL_HZ,
        ticks=TICKS,
        kill_at_tick=KILL_AT,
        kill=kill,
    )


def zenoh_kill(models: Path, workdir: Path, bundle, load: int) -> tuple[KillRun, float, dict]:
    with ZenohRouter(workdir) as servers_side, ZenohRouter(workdir, connect=(servers_side.endpoint,)) as robots_side:
        replicas = [LocalServer(models, workdir, zenoh_connect=(servers_side.endpoint,)).start() for _ in range(2)]
        try:
            for r in replicas:
                r.wait_ready()
            killed_at: list[float] = []

            def kill() -> None:
                replicas[0].kill()
                killed_at.append(time.monotonic())
                replicas[0].start()  # the replacement, on the same ports

            def make_client() -> ZenohPolicyClient:
                return ZenohPolicyClient(
                    bundle.name, connect=[robots_side.endpoint], mode="client", failover=True, timeout_s=5
                )

            with make_client() as client:
                with background_load(make_client, load, bundle) as seen:
                    run = _run(client, bundle, kill)
                replacement = float("nan")
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline:  # the robot's next turns reach the new process
                    try:
                        if replicas[0].requests_total("zenoh", "200") > 0:
                            replacement = time.monotonic() - killed_at[0]
                            break
                    except OSError:
                        pass
                    client.predict(request_obs(bundle, spread=0.05))
            return run, replacement, seen
        finally:
            for r in replicas:
                r.stop()


def ray_kill(models: Path, bundle, load: int) -> tuple[KillRun, float, dict]:
    with local_ray_serve(models, replicas=2, cpus_per_replica=1) as url:
        killed_at: list[float] = []

        def kill() -> None:
            kill_one_ray_replica()
            killed_at.append(time.monotonic())

        def make_client() -> PolicyClient:
            return PolicyClient(url, model=bundle.name, failover=True, timeout_s=5)

        with make_client() as client, background_load(make_client, load, bundle) as seen:
            run = _run(client, bundle, kill)
        replacement = float("nan")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if running_ray_replicas() == 2:
                replacement = time.monotonic() - killed_at[0]
                break
            time.sleep(0.2)
        return run, replacement, seen


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.failover", description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--paths", nargs="+", choices=("zenoh", "ray"), default=["zenoh", "ray"])
    p.add_argument("--kills", type=int, default=3)
    p.add_argument("--load", type=int, default=3, help="more clients sending back to back during the kill")
    p.add_argument("--csv", type=Path, default=None)
    a = p.parse_args(argv)
    bundle_dir = a.bundle or default_bundle_dir()
    bundle = read_bundle(bundle_dir)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-failover-") as tmp:
        models = Path(tmp) / "models"
        shutil.copytree(bundle_dir, models / bundle.name / bundle.version)
        for path in a.paths:
            for k in range(a.kills):
                run, replacement, seen = (
                    zenoh_kill(models, Path(tmp) / f"z{k}", bundle, a.load)
                    if path == "zenoh"
                    else ray_kill(models, bundle, a.load)
                )
                row = {
                    "path": path,
                    "kill": k,
                    "ticks": run.ticks,
                    "hold_ticks": run.hold_ticks,
                    "chunks": run.chunks,
                    "longest_gap_ticks": run.longest_gap_ticks,
                    "longest_gap_ms": run.longest_gap_ticks * 1000 / CONTROL_HZ,
                    "gap_around_kill_ticks": run.gap_around_kill_ticks,
                    "resent": run.resent,
                    "errors": run.errors,
                    "replacement_s": round(replacement, 2),
                    "load_answered": seen["answered"],
                    "load_failed": seen["failed"],
                    "load_resent": seen["resent"],
                }
                rows.append(row)
                print(row, flush=True)
    print(f"\n{bundle.name}: {bundle.n_action_steps}-row chunks at {CONTROL_HZ:.0f} Hz, one of two replicas killed")
    print(
        f"{'path':6} {'kill':>4} {'holds':>5} {'gap max':>8} {'at kill':>7} {'resent':>6} {'errors':>6} "
        f"{'repl. s':>7} {'load ok / failed / resent':>26}"
    )
    for r in rows:
        load = f"{r['load_answered']} / {r['load_failed']} / {r['load_resent']}"
        print(
            f"{r['path']:6} {r['kill']:>4} {r['hold_ticks']:>5} {r['longest_gap_ticks']:>8} "
            f"{r['gap_around_kill_ticks']:>7} {r['resent']:>6} {r['errors']:>6} {r['replacement_s']:>7} {load:>26}"
        )
    if a.csv:
        write_csv_rows(rows, a.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
