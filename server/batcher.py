"""Dynamic batching: one worker thread per served model, off the event loop.

Requests for one model that are
queued together (up to ``max_batch_size``, waiting at most
``max_queue_delay`` after the oldest arrived while requests overlap; a lone client in request-response is
not held) and ask for the same number of denoising steps are computed as one onnxruntime batch; each keeps
its own noise, drawn from its own seed, so its answer is
the one it would get alone.  The queue is bounded (full -> 503 with Retry-After); a request whose
deadline passed while queued is answered 504 without being computed; a request whose caller went away
(its future cancelled) is skipped.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from server.errors import ApiError
from server.metrics import Metrics
from server.runtime import OrtPolicy

log = logging.getLogger("dpag.server")


@dataclass
class Job:
    obs: dict[str, np.ndarray]  # key -> (n_obs_steps, *shape), validated
    seed: int
    num_steps: int
    request_id: str
    transport: str
    deadline: float  # time.monotonic()
    obs_timestamp: float | None = None
    prefix: np.ndarray | None = None  # float32 (d, action_dim) to inpaint, env units, validated
    enqueued: float = 0.0  # time.monotonic() when queued
    future: Future = field(default_factory=Future)


@dataclass(frozen=True)
class Result:
    actions: np.ndarray  # float32 (horizon, action_dim)
    queue_s: float
    inference_s: float
    batch_size: int
    prefix_len: int | None = None  # d of the request's prefix_actions, when it sent one


class Batcher:
    def __init__(
        self,
        name: str,
        policy: OrtPolicy,
        metrics: Metrics,
        *,
        max_batch_size: int,
        max_queue_delay_s: float,
        capacity: int,
    ):
        self.name = name
        self.policy = policy
        self.metrics = metrics
        self.max_batch_size = max_batch_size
        self.max_queue_delay_s = max_queue_delay_s
        self.capacity = capacity
        self._q: deque[Job] = deque()
        self._cv = threading.Condition()
        self._closed = False
        self._drain_until = math.inf
        self._last_batch_s = 0.0
        # whether requests overlapped lately (last batch > 1, or work queued while it computed): only then is
        # it worth holding a request for up to max_queue_delay; a lone client in request-response never waits
        self._overlap = True
        self._busy = False  # a batch is being computed
        self._thread = threading.Thread(target=self._run, name=f"dpag-batcher-{name}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer side (any thread)
    def submit(self, job: Job) -> Future:
        with self._cv:
            if self._closed:
                raise ApiError("shutting_down", f"model {self.name!r} is being unloaded or the server is stopping")
            if len(self._q) >= self.capacity:
                wait = max(1, math.ceil(self._last_batch_s * (len(self._q) / self.max_batch_size + 1)))
                raise ApiError(
                    "queue_full",
                    f"the queue of model {self.name!r} is full ({self.capacity} requests)",
                    {"queue_capacity": self.capacity},
                    retry_after_s=wait,
                )
            job.enqueued = time.monotonic()
            self._q.append(job)
            self.metrics.queue_depth.labels(self.name).set(len(self._q))
            self._cv.notify()
        return job.future

    @property
    def accepting(self) -> bool:
        return not self._closed

    def close(self, drain_s: float) -> None:
        """Stop taking work; keep computing what is queued for ``drain_s`` seconds, then refuse the rest (503)."""
        with self._cv:
            self._closed = True
            self._drain_until = time.monotonic() + drain_s
            self._cv.notify_all()

    def join(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()

    # ------------------------------------------------------------------ worker
    def _take(self) -> list[Job] | None:
        with self._cv:
            while not self._q or self._busy:
                if self._closed and not self._q:
                    return None
                self._cv.wait()
            if self._closed and time.monotonic() >= self._drain_until:
                refused = list(self._q)
                self._q.clear()
                self.metrics.queue_depth.labels(self.name).set(0)
                for j in refused:
                    if j.future.set_running_or_notify_cancel():
                        j.future.set_exception(ApiError("shutting_down", "the server is stopping; not computed"))
                return []
            steps = self._q[0].num_steps
            gather_until = self._q[0].enqueued + (self.max_queue_delay_s if self._overlap else 0.0)
            while not self._closed:
                n = sum(1 for j in self._q if j.num_steps == steps)
                left = gather_until - time.monotonic()
                if n >= self.max_batch_size or left <= 0:
                    break
                self._cv.wait(left)
            batch: list[Job] = []
            rest: deque[Job] = deque()
            for j in self._q:
                (batch if j.num_steps == steps and len(batch) < self.max_batch_size else rest).append(j)
            self._q = rest
            self.metrics.queue_depth.labels(self.name).set(len(rest))
            self._busy = True
            return batch

    def _run(self) -> None:
        while True:
            batch = self._take()
            if batch is None:
                return
            if batch:
                try:
                    self._compute(batch)
                finally:
                    with self._cv:
                        self._busy = False

    def _compute(self, batch: list[Job]) -> None:
        now = time.monotonic()
        live = []
        for j in batch:
            if not j.future.set_running_or_notify_cancel():
                continue  # the caller went away
            if now > j.deadline:
                j.future.set_exception(
                    ApiError(
                        "deadline_exceeded",
                        f"deadline passed after {1000 * (now - j.enqueued):.1f} ms in the queue; not computed",
                    )
                )
                continue
            live.append(j)
        if not live:
            return
        t0 = time.perf_counter()
        try:
            obs = {k: np.stack([j.obs[k] for j in live]) for k in live[0].obs}
            noise = self.policy.noise([j.seed for j in live], live[0].num_steps)
            prefixes = [j.prefix for j in live]
            actions = self.policy.predict(
                obs, noise, live[0].num_steps, prefixes if any(p is not None and len(p) for p in prefixes) else None
            )
        except Exception as e:  # noqa: BLE001 - a failing graph must answer, not kill the worker
            log.exception("inference failed for model %s (batch of %d)", self.name, len(live))
            for j in live:
                j.future.set_exception(ApiError("inference_failed", f"inference failed: {type(e).__name__}"))
            return
        dt = time.perf_counter() - t0
        finite = np.isfinite(actions).reshape(len(live), -1).all(axis=1)
        self._last_batch_s = dt
        self._overlap = len(live) > 1 or bool(self._q)
        self.metrics.inference.labels(self.name).observe(dt)
        self.metrics.batch_size.labels(self.name).observe(len(live))
        for i, j in enumerate(live):
            q = now - j.enqueued
            self.metrics.queue_wait.labels(self.name, j.transport).observe(q)
            if not finite[i]:  # no response ever carries a non-finite action (DESIGN.md §4)
                j.future.set_exception(
                    ApiError(
                        "non_finite_actions",
                        "the model produced non-finite actions for this observation; nothing to execute",
                    )
                )
                continue
            j.future.set_result(
                Result(actions[i].copy(), q, dt, len(live), None if j.prefix is None else len(j.prefix))
            )
