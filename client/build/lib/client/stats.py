"""Client-side latency statistics: per-call timings and rolling percentiles.

``Timing`` is what one call measured; ``LatencyStats`` keeps the last ``window`` timings and gives
rolling p50/p95/p99 of the client round trip, the server's own time and the network (round trip minus
server time), readable from Python (``summary()``) and printable (``table()``).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

FIELDS = ("round_trip_ms", "server_ms", "network_ms", "queue_ms", "inference_ms")


@dataclass(frozen=True)
class Timing:
    """Timings of one predict call, in milliseconds.

    round_trip_ms: measured by the client, from sending the request to holding the decoded reply.
    server_ms / queue_ms / inference_ms: reported by the server in the reply's ``timing`` (None if absent).
    network_ms: round_trip_ms - server_ms (transport, encoding and framework overhead), None without server_ms.
    """

    round_trip_ms: float
    server_ms: float | None = None
    queue_ms: float | None = None
    inference_ms: float | None = None

    @property
    def network_ms(self) -> float | None:
        if self.server_ms is None:
            return None
        return max(self.round_trip_ms - self.server_ms, 0.0)

    @classmethod
    def from_reply(cls, round_trip_s: float, reply_timing: dict[str, Any] | None) -> Timing:
        """Timing from the measured round trip (seconds) and the reply's ``timing`` map (ms values)."""
        t = reply_timing if isinstance(reply_timing, dict) else {}

        def ms(name: str) -> float | None:
            v = t.get(name)
            return None if v is None else float(v)

        return cls(
            round_trip_ms=round_trip_s * 1e3,
            server_ms=ms("server_ms"),
            queue_ms=ms("queue_ms"),
            inference_ms=ms("inference_ms"),
        )


class LatencyStats:
    """Rolling window of ``Timing`` records; thread safe."""

    def __init__(self, window: int = 1000):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self._rows: deque = deque(maxlen=window)
        self._lock = threading.Lock()
        self.count = 0  # calls recorded since creation (not bounded by the window)

    def record(self, timing: Timing) -> None:
        with self._lock:
            self._rows.append(timing)
            self.count += 1

    def clear(self) -> None:
        with self._lock:
            self._rows.clear()
            self.count = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._rows)

    def timings(self) -> list[Timing]:
        """The timings in the window, oldest first."""
        with self._lock:
            return list(self._rows)

    def values(self, field: str) -> np.ndarray:
        if field not in FIELDS:
            raise KeyError(f"unknown timing field {field!r}; known: {FIELDS}")
        with self._lock:
            rows = list(self._rows)
        vals = [getattr(r, field) for r in rows]
        return np.array([v for v in vals if v is not None], dtype=np.float64)

    def summary(self) -> dict:
        """{field: {"n", "mean", "p50", "p95", "p99", "max"}} over the window (fields without data: n=0, NaN)."""
        out = {}
        for f in FIELDS:
            v = self.values(f)
            if v.size:
                p50, p95, p99 = np.percentile(v, [50, 95, 99])
                out[f] = {
                    "n": int(v.size),
                    "mean": float(v.mean()),
                    "p50": float(p50),
                    "p95": float(p95),
                    "p99": float(p99),
                    "max": float(v.max()),
                }
            else:
                nan = float("nan")
                out[f] = {"n": 0, "mean": nan, "p50": nan, "p95": nan, "p99": nan, "max": nan}
        return out

    def table(self, title: str | None = None) -> str:
        """The summary as a fixed-width text table (milliseconds)."""
        s = self.summary()
        lines = []
        if title:
            lines.append(title)
        lines.append(f"{'latency (ms)':<15}{'n':>6}{'mean':>9}{'p50':>9}{'p95':>9}{'p99':>9}{'max':>9}")
        for f in FIELDS:
            r = s[f]
            if r["n"] == 0:
                continue
            name = f[:-3]
            lines.append(
                f"{name:<15}{r['n']:>6d}{r['mean']:>9.2f}{r['p50']:>9.2f}{r['p95']:>9.2f}"
                f"{r['p99']:>9.2f}{r['max']:>9.2f}"
            )
        return "\n".join(lines)
