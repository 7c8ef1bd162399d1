"""The service on Ray Serve (``server.ray_app``): a local Ray cluster on 127.0.0.1, two replicas of the tiny bundle.

One module-scoped cluster (Ray takes seconds to start); every test is bounded by its client's deadline.
"""

from __future__ import annotations

import re
import threading
import time
import urllib.request

import numpy as np
import pytest
import yaml

from client import PolicyClient
from devkit.fleet import kill_one_ray_replica, local_ray_serve, running_ray_replicas
from devkit.tiny_bundle import make_tiny_bundle, random_obs
from server.launch import REPO, LocalServer

ray = pytest.importorskip("ray", reason="the Ray Serve tests need the ray extra: pip install 'dpag[ray]'")
from ray.serve.schema import ServeDeploySchema  # noqa: E402

pytestmark = pytest.mark.slow

QUEUE_DELAY_MS = 1500  # while requests overlap, each waits this long for a batch: time to kill a replica under it


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ray")
    make_tiny_bundle(tmp / "models")
    with local_ray_serve(tmp / "models", 2, 0.5, {"DPAG_MAX_QUEUE_DELAY_MS": str(QUEUE_DELAY_MS)}) as url:
        yield url, tmp


def _server_ids(url: str) -> set[str]:
    text = urllib.request.urlopen(url + "/metrics", timeout=10).read().decode()
    return set(re.findall(r'server_id="([^"]+)"', text))


def test_the_same_answer_through_ray_as_through_uvicorn(cluster):
    url, tmp = cluster
    obs = random_obs()
    with PolicyClient(url, model="tiny", timeout_s=20) as c:
        through_ray = c.predict(obs, seed=5)
        info = c.info()
    with LocalServer(tmp / "models", tmp / "uvicorn", zenoh=False) as srv, PolicyClient(srv.url, model="tiny") as c:
        np.testing.assert_array_equal(c.predict(obs, seed=5), through_ray)
        assert c.info() == info


def test_each_replica_names_itself_in_its_metrics(cluster):
    url, _ = cluster
    seen: set[str] = set()
    deadline = time.monotonic() + 30
    while len(seen) < 2 and time.monotonic() < deadline:  # the proxy sends each scrape to one replica
        seen |= _server_ids(url)
    assert len(seen) == 2


def test_a_replica_killed_under_load_loses_no_request(cluster):
    url, _ = cluster
    obs = random_obs()
    with PolicyClient(url, model="tiny", timeout_s=20) as c:
        want = c.predict(obs, seed=9)
    answers: list = []
    clients = [PolicyClient(url, model="tiny", timeout_s=20, failover=True) for _ in range(4)]

    def load(c: PolicyClient) -> None:
        for _ in range(3):
            answers.append(c.predict(obs, seed=9))

    threads = [threading.Thread(target=load, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    time.sleep(QUEUE_DELAY_MS / 2000)  # the first requests sit in both replicas' batch queues
    kill_one_ray_replica()
    for t in threads:
        t.join(60)
    assert len(answers) == 12  # every call answered: requests the victim held were resent (counted in c.resent),
    for a in answers:  # the others Serve's router sent elsewhere; which of the two varies with the timing
        np.testing.assert_array_equal(a, want)
    deadline = time.monotonic() + 90  # Serve replaces the replica
    while running_ray_replicas() < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert running_ray_replicas() == 2


def test_the_serve_config_and_the_kuberay_manifest_parse_as_ray_serve_configs():
    config = yaml.safe_load((REPO / "deploy" / "ray_serve.yaml").read_text())
    schema = ServeDeploySchema.parse_obj(config)
    app = schema.applications[0]
    assert app.import_path == "server.ray_app:app"
    autoscaling = app.deployments[0].autoscaling_config
    assert autoscaling["min_replicas"] >= 1 and autoscaling["target_ongoing_requests"] > 0
    manifest = yaml.safe_load((REPO / "deploy" / "kuberay" / "rayservice.yaml").read_text())
    assert manifest["kind"] == "RayService" and manifest["apiVersion"].startswith("ray.io/")
    inner = ServeDeploySchema.parse_obj(yaml.safe_load(manifest["spec"]["serveConfigV2"]))
    assert inner.applications[0].import_path == "server.ray_app:app"


def test_replica_threads_follow_the_cpus_ray_gives_it():
    from server.config import Settings
    from server.ray_app import replica_settings

    s = replica_settings(Settings(), "r1", 2.0)
    assert (s.server_id, s.ort_intra_threads) == ("r1", 2)
    assert replica_settings(Settings(), "r1", 0.5).ort_intra_threads == 1
    assert replica_settings(Settings(ort_intra_threads=3), "r1", 1.0).ort_intra_threads == 3
