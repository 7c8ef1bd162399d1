"""The decode pool: requests that carry JPEG frames are validated on its threads (DESIGN.md §5)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

from server.errors import ApiError


class DecodePool:
    """Where requests with JPEG frames are validated: ``workers`` threads, so a decode never holds the event loop
    (``/healthz`` and other robots' requests stay answered) nor a Zenoh callback thread, and at most ``capacity``
    such requests in it, running or waiting; one more is refused with 503 and Retry-After, as the batcher's full
    queue is."""

    def __init__(self, workers: int, capacity: int):
        self.capacity = capacity
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="dpag-decode")
        self._lock = threading.Lock()
        self.pending = 0

    def run(self, fn: Callable[..., Any], *args: Any) -> Future:
        with self._lock:
            if self.pending >= self.capacity:
                raise ApiError(
                    "queue_full",
                    f"{self.pending} requests with JPEG frames are waiting to be decoded (the limit); retry shortly",
                    retry_after_s=1,
                )
            self.pending += 1
        fut = self._pool.submit(fn, *args)
        fut.add_done_callback(self._done)
        return fut

    def _done(self, _: Future) -> None:
        with self._lock:
            self.pending -= 1

    def close(self) -> None:
        self._pool.shutdown(wait=False)  # what is left still runs, and meets closed batchers: error replies
