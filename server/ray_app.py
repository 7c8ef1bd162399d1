"""``serve run server.ray_app:app``: the same service on Ray Serve, for replicas and autoscaling (DESIGN.md §11).

Each replica builds the very app ``uvicorn server.app:app`` runs (``server.app.create_app``) behind Ray Serve's
FastAPI ingress, so routes, validation, the error map, batching, metrics, the openpi-compatible WebSocket and
Zenoh are the same code. Ray Serve runs the app's lifespan in the replica: models load from ``DPAG_MODELS_DIR``
and the replica's Zenoh session opens there, and closes when the replica stops.

What a replica takes from Ray (``replica_settings``):

* ``server_id`` is the replica's id, so the Prometheus series and the Zenoh liveliness token name it;
* onnxruntime's intra-op threads follow the CPUs Ray assigned it (``ray_actor_options.num_cpus``).

``serve run server.ray_app:app`` serves one replica of one CPU; replicas and autoscaling come from the Serve
config (``serve deploy deploy/ray_serve.yaml`` on a cluster: ``num_replicas``, or
``autoscaling_config`` with ``target_ongoing_requests`` and min / max replicas). Ray is the ``ray`` extra
(``pip install 'dpag[ray]'``); nothing else in ``server/`` imports it.
"""

from __future__ import annotations

import dataclasses
import math

from ray import serve

from server.app import create_app
from server.config import Settings
from server.http_transport import PolicyApp


def replica_settings(settings: Settings, replica_id: str, cpus: float | None) -> Settings:
    """``settings`` for one replica: its id as ``server_id``, and one intra-op thread per CPU Ray gave it
    (unless ``DPAG_ORT_INTRA_THREADS`` says otherwise)."""
    threads = settings.ort_intra_threads
    if threads is None and cpus:
        threads = max(1, math.floor(cpus))
    return dataclasses.replace(settings, server_id=replica_id, ort_intra_threads=threads)


def build_replica_app() -> PolicyApp:
    """Run by Ray Serve in each replica, when it starts."""
    import ray

    replica = serve.get_replica_context()
    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU")
    return create_app(replica_settings(Settings.from_env(), replica.replica_tag, cpus))


@serve.deployment(name="PolicyServer", ray_actor_options={"num_cpus": 1}, max_ongoing_requests=64)
@serve.ingress(build_replica_app)
class PolicyServer:
    """One replica: the whole app of ``server.app`` (Ray Serve's deployment/ingress split, in one deployment:
    the batcher sits behind the ingress in the same process, which is where the batch forms)."""


app = PolicyServer.bind()  # type: ignore[attr-defined]  # serve.deployment makes the class a Deployment
