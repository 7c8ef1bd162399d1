"""What the fleet tests and benchmarks share: Zenoh router processes, a local Ray Serve cluster of the policy server,
and a 10 Hz control loop driven through a replica's death."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from client import ActionChunker
from server.launch import REPO, free_port


class ZenohRouter:
    """``python -m server.zenoh_router`` on ``tcp/127.0.0.1:<free port>``, linked to the ``connect`` routers."""

    def __init__(self, workdir: Path, connect: tuple[str, ...] = ()):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.connect = tuple(connect)
        Path(workdir).mkdir(parents=True, exist_ok=True)
        self.log_path = Path(workdir) / f"router-{self.endpoint.rsplit(':', 1)[-1]}.log"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 30.0) -> ZenohRouter:
        cmd = [sys.executable, "-m", "server.zenoh_router", "--listen", self.endpoint]
        for e in self.connect:
            cmd += ["--connect", e]
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while "zenoh router" not in self.log_path.read_text(errors="replace"):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"router did not start:\n{self.log_path.read_text(errors='replace')[-2000:]}")
            time.sleep(0.05)
        return self

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)

    def __enter__(self) -> ZenohRouter:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@contextmanager
def local_ray_serve(models: Path, replicas: int, cpus_per_replica: float, env: dict | None = None) -> Iterator[str]:
    """A Ray cluster on 127.0.0.1 (2 CPUs) running ``server.ray_app``'s deployment with ``replicas`` replicas of
    ``models``, Serve's proxy on a free loopback port; yields its URL; shut down on exit."""
    import ray
    from ray import serve

    # Serve's proxy must report ready within 5 s by default, which a loaded 2-core machine misses
    os.environ.setdefault("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "120")
    env_vars = {"DPAG_MODELS_DIR": str(models), "DPAG_ZENOH": "0", **(env or {})}
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        runtime_env={"env_vars": env_vars},
        configure_logging=False,
    )
    try:
        port = free_port()
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        from server.ray_app import PolicyServer

        deployment = PolicyServer.options(num_replicas=replicas, ray_actor_options={"num_cpus": cpus_per_replica})
        serve.run(deployment.bind(), name=RAY_APP, route_prefix="/")
        yield f"http://127.0.0.1:{port}"
    finally:
        serve.shutdown()
        ray.shutdown()


#: the Serve application name ``local_ray_serve`` deploys under
RAY_APP = "dpag"


def kill_one_ray_replica() -> None:
    """Kill one replica actor of the policy server (no restart of that actor: Serve starts a replacement)."""
    import ray

    actor = next(a for a in ray.util.list_named_actors(all_namespaces=True) if "PolicyServer" in a["name"])
    ray.kill(ray.get_actor(actor["name"], namespace=actor["namespace"]), no_restart=True)


def running_ray_replicas() -> int:
    from ray import serve

    return serve.status().applications[RAY_APP].deployments["PolicyServer"].replica_states.get("RUNNING", 0)


@dataclass(frozen=True)
class KillRun:
    """One control loop through a replica's death, counted in ticks."""

    ticks: int
    hold_ticks: int
    chunks: int  # fresh chunks the loop switched to
    longest_gap_ticks: int  # the most ticks between two fresh chunks (one chunk's window is n_action_steps)
    gap_around_kill_ticks: int  # the same, for the gap that spans the kill
    resent: int  # requests the client resent to another replica
    errors: int  # requests that failed to the chunker (the caller saw them)


def drive_through_kill(
    policy,
    obs: dict[str, np.ndarray],
    *,
    n_action_steps: int,
    n_obs_steps: int,
    control_hz: float,
    ticks: int,
    kill_at_tick: int,
    kill: Callable[[], None],
) -> KillRun:
    """Run ``ticks`` ticks of an ``ActionChunker`` at ``control_hz`` on ``policy`` (seeded requests), call ``kill()``
    at ``kill_at_tick``, and count what the loop saw. ``obs`` is one step's observation, repeated."""
    chunker = ActionChunker(policy, n_action_steps, control_hz, n_obs_steps=n_obs_steps)
    period = 1.0 / control_hz
    switches: list[int] = []
    last_chunk = None
    errors = 0
    try:
        chunker.warmup(obs)
        t_next = time.monotonic()
        for tick in range(ticks):
            if tick == kill_at_tick:
                kill()
            chunker.act(obs)
            step = chunker.last_step
            assert step is not None
            if step.source == "chunk" and step.obs_tick != last_chunk:
                switches.append(tick)
                last_chunk = step.obs_tick
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        stats = chunker.stats()
        errors = stats.get("errors", 0)
    finally:
        chunker.close()
    edges = [0, *switches, ticks]
    gaps = np.diff(edges)
    around = next((b - a for a, b in zip(edges, edges[1:]) if a <= kill_at_tick < b), 0)
    return KillRun(
        ticks=ticks,
        hold_ticks=int(stats["hold_ticks"]),
        chunks=len(switches),
        longest_gap_ticks=int(gaps.max()),
        gap_around_kill_ticks=int(around),
        resent=int(getattr(policy, "resent", 0)),
        errors=int(errors),
    )
