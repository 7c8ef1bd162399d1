"""The fleet's deployment files (deploy/): each parsed and checked against what the code serves and exports."""

from __future__ import annotations

import json
import re

import pytest
import zenoh

from server import zenoh_config
from server.launch import REPO
from server.metrics import Metrics

yaml = pytest.importorskip("yaml", reason="PyYAML comes with the ray extra")

DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "compose"


def _compose() -> dict:
    return yaml.safe_load((COMPOSE / "docker-compose.yml").read_text())


def _replicas(compose: dict) -> dict[str, dict]:
    return {n: s for n, s in compose["services"].items() if s.get("environment", {}).get("DPAG_SERVER_ID")}


def _exported_names() -> set[str]:
    """Every sample name the server's /metrics shows once each metric has a value."""
    m = Metrics("r1")
    m.observe_request("m", "http", 200, 0.01)
    m.queue_wait.labels("m", "http").observe(0.001)
    m.inference.labels("m").observe(0.01)
    m.batch_size.labels("m").observe(2)
    m.queue_depth.labels("m").set(0)
    m.models_loaded.set(1)
    m.reloads.labels("ok").inc()
    return set(re.findall(r"^(dpag_\w+)[{ ]", m.render()[0].decode(), re.M))


def test_the_compose_fleet_has_a_router_two_replicas_a_robot_prometheus_and_grafana():
    compose = _compose()
    assert {"router", "robot", "prometheus", "grafana"} <= set(compose["services"])
    replicas = _replicas(compose)
    assert len(replicas) == 2
    for svc in replicas.values():
        (mount,) = [v for v in svc["volumes"] if v.endswith(":/etc/dpag/replica.json5:ro")]
        cfg = zenoh.Config.from_file(str((COMPOSE / mount.split(":")[0]).resolve()))
        assert json.loads(cfg.get_json("mode")) == "client"
        assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/router:7447"]
    robot = compose["services"]["robot"]["command"]
    assert "--failover" in robot and robot[robot.index("--zenoh-connect") + 1] == "tcp/router:7447"


def test_prometheus_scrapes_every_replica():
    compose = _compose()
    prom = yaml.safe_load((COMPOSE / "prometheus.yml").read_text())
    targets = {t for job in prom["scrape_configs"] for sc in job["static_configs"] for t in sc["targets"]}
    assert targets == {f"{name}:8000" for name in _replicas(compose)}


def test_every_dashboard_panel_queries_metrics_the_server_exports():
    dash = json.loads((DEPLOY / "grafana" / "dpag-fleet.json").read_text())
    exported = _exported_names()
    titles = []
    for panel in dash["panels"]:
        names = {n for t in panel["targets"] for n in re.findall(r"\b(dpag_\w+?)(?:\[|\{|\)|\s|$)", t["expr"])}
        assert names, f"panel {panel['title']!r} queries no dpag metric"
        assert names <= exported, f"panel {panel['title']!r}: {sorted(names - exported)} are not exported"
        titles.append(panel["title"].lower())
    for watched in ("latency", "queue wait", "batch size", "chunks per second", "503", "replicas up"):
        assert any(watched in t for t in titles), watched


def test_grafana_provisions_the_dashboard_folder_it_mounts():
    grafana = _compose()["services"]["grafana"]
    provider = yaml.safe_load((COMPOSE / "grafana/provisioning/dashboards/dpag.yml").read_text())["providers"][0]
    mounts = {v.split(":")[1]: v.split(":")[0] for v in grafana["volumes"]}
    assert (COMPOSE / mounts[provider["options"]["path"]] / "dpag-fleet.json").is_file()


def test_the_fleet_router_config_authenticates_what_it_exposes():
    cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    acc = zenoh_config.access(cfg)
    assert acc.exposed and acc.authentication == "usrpwd"
