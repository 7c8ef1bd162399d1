"""Prometheus metrics (DESIGN.md §9): base units, ``_seconds`` / ``_total``, labels model, transport, status.

Each app owns its registry, so several apps (tests, reloads) never clash on names. Every series also carries
``server_id``, the replica that counted it: behind a Ray Serve proxy a scrape of ``/metrics`` reaches one
replica of several, and the label keeps their series apart.
"""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

#: 0.5 ms .. 2 s, so latency targets fall inside the buckets
LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.075,
    0.1,
    0.15,
    0.2,
    0.3,
    0.5,
    0.75,
    1.0,
    1.5,
    2.0,
)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128)


class _WithLabels:
    """A collector that yields another registry's metrics with ``labels`` added to every sample."""

    def __init__(self, registry: CollectorRegistry, labels: dict[str, str]):
        self.registry, self.labels = registry, labels

    def collect(self):
        for family in self.registry.collect():
            family.samples = [s._replace(labels={**s.labels, **self.labels}) for s in family.samples]
            yield family


class Metrics:
    def __init__(self, server_id: str) -> None:
        self.exposed = CollectorRegistry(auto_describe=False)
        r = self.registry = CollectorRegistry()
        self.exposed.register(_WithLabels(r, {"server_id": server_id}))
        self.requests = Counter(
            "dpag_requests", "Predict requests answered", ["model", "transport", "status"], registry=r
        )
        self.request_duration = Histogram(
            "dpag_request_duration_seconds",
            "Predict request time in the server, receipt to answer",
            ["model", "transport", "status"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.queue_wait = Histogram(
            "dpag_queue_wait_seconds",
            "Time a request waited in the batch queue",
            ["model", "transport"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "dpag_inference_seconds",
            "Compute time of one batch (noise, encoder, all denoising steps)",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "dpag_batch_size", "Requests computed together in one batch", ["model"], buckets=BATCH_BUCKETS, registry=r
        )
        self.queue_depth = Gauge("dpag_queue_depth", "Requests waiting in the batch queue", ["model"], registry=r)
        self.models_loaded = Gauge("dpag_models_loaded", "Models being served", registry=r)
        self.reloads = Counter("dpag_reloads", "Model directory re-scans", ["result"], registry=r)
        # (model, transport, status) -> its two children: .labels() validates and locks on every call
        self._request_children: dict[tuple[str, str, str], tuple] = {}

    def observe_request(self, model: str, transport: str, status: int | str, seconds: float) -> None:
        key = (model, transport, str(status))
        children = self._request_children.get(key)
        if children is None:
            children = self._request_children[key] = (self.requests.labels(*key), self.request_duration.labels(*key))
        children[0].inc()
        children[1].observe(seconds)

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.exposed), CONTENT_TYPE_LATEST
