"""A hostile Zenoh peer: a fixed corpus of bad queries and streamed observations, sent against one server, with the
server's resident memory read after each repeat.

The corpus (about 400 payloads, each sent as a query and as an observation; the same kinds and sizes every
repeat, with fresh names): undecodable bytes, msgpack that is not a request, unknown fields and keys, wrong dtypes
and shapes, arrays up to ~7 MB (under the body limit), bodies over the limit (9-15 MB, under Zenoh's message cap),
NaN and inf, bad prefixes, request ids that are too long (up to 100,000 characters), hold control characters or are
not strings, model names that are not served (up to 10,000 characters, new ones every repeat), and some valid
requests. Observations come from a new robot id every message. Every send waits (bounded) for its answer, so a
repeat ends with the server idle.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import msgpack
import numpy as np

from client import protocol, wire


def robots(seed: int, n: int = 8) -> list[str]:
    """The robots a repeat's observations come from: ``n`` ids, new ones every seed (``n`` as many as the payloads:
    a new robot for every message)."""
    return [f"hostile-{seed}-{i}" for i in range(n)]


@dataclass
class RepeatResult:
    answered: int  # queries and observations that got a reply or an error reply
    silent: int  # those that got nothing within the wait (above Zenoh's message cap, by design)
    seconds: float


def _valid(info: protocol.ModelInfo, rng: np.random.Generator) -> dict:
    obs = {}
    for k, s in info.obs_spec.items():
        shape = (info.n_obs_steps, *s.shape)
        obs[k] = (
            rng.integers(0, 256, shape, dtype=np.uint8)
            if s.dtype == "uint8"
            else rng.uniform(-1, 1, shape).astype(np.float32)
        )
    return {"obs": obs}


def corpus(info: protocol.ModelInfo, seed: int = 0) -> list[bytes]:
    """The hostile payloads (about 300), deterministic in ``seed``: every seed sends the same kinds and sizes, and
    its own model names, keys and request ids (a server that keeps something per name grows with each seed)."""
    rng = np.random.default_rng(seed)
    key = next(iter(info.obs_spec))
    out: list[bytes] = []

    def request(**changes) -> bytes:
        req = _valid(info, rng)
        req.update(changes)
        return wire.packb(req)

    for n in (1, 7, 100, 4096, 65536):
        out += [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for _ in range(4)]  # not msgpack
    out += [msgpack.packb(x) for x in ([1, 2, 3], 42, "obs", None, True, {"no_obs": 1}, {b"\xff": 1})] * 3
    for _ in range(20):
        out.append(wire.packb({"obs": {f"k{seed}_{i}_{'x' * int(rng.integers(1, 200))}": 0 for i in range(50)}}))
        out.append(request(**{f"field{i}": i for i in range(30)}))
    for dtype in (np.float64, np.int32, np.uint8, np.bool_, np.float16):
        for shape in ((1,), (3, 7), (info.n_obs_steps, 999)):
            bad = _valid(info, rng)
            bad["obs"][key] = np.zeros(shape, dtype)
            out += [wire.packb(bad)] * 2
    for mb in (1, 3, 7):
        huge = _valid(info, rng)
        huge["obs"][key] = np.zeros(mb * 2**18, np.float32)  # mb MB of float32
        out += [wire.packb(huge)] * 5
    for mb in (9, 11, 13, 15):  # over the 8 MiB body limit, under Zenoh's 16 MiB message cap: a 413
        huge = _valid(info, rng)
        huge["obs"][key] = np.zeros(mb * 2**18, np.float32)
        out += [wire.packb(huge)] * 2
    for bad_value in (np.nan, np.inf, -np.inf, 1e38):
        for _ in range(5):
            bad = _valid(info, rng)
            bad["obs"][key] = np.full_like(bad["obs"][key], bad_value)
            out.append(wire.packb(bad))
    for rid in ("x" * 100_000, f"{seed}" * 129, f"nul{seed}\x00", "a\r\nX-Injected: 1", "", "€" * 5000):
        out += [request(request_id=rid)] * 5
    out += [request(request_id=v) for v in (1, 2.5, [1], {"a": 1}, b"bytes", None) for _ in range(3)]
    for prefix in (np.zeros((99, 9), np.float32), np.full((1, 1), np.nan, np.float32), "rows"):
        out += [request(prefix_actions=prefix)] * 5
    out += [request(seed=s) for s in (-1, "seed", 1.5, True)] * 3
    out += [request(num_inference_steps=n) for n in (0, -5, 10**9, "16")] * 3
    names = [f"model-{seed}-{i}-" + "m" * int(rng.integers(1, 10_000)) for i in range(24)]
    out += [request(model=m) for m in [*names, 7, ["x"]]]  # the stream's model: fresh names every seed
    out += [request(seed=int(s)) for s in rng.integers(0, 2**31, 40)]
    out += framing(info, rng)
    return out


def framing(info: protocol.ModelInfo, rng: np.random.Generator) -> list[bytes]:
    """Malformed msgpack and framing cases (the HTTP hostile bodies' kinds): truncated and padded messages, length
    prefixes that claim more than follows, ext types and timestamps, ndarray maps with object dtypes or shapes their
    data does not fill, invalid UTF-8, deep nesting, long strings."""
    good = wire.packb(_valid(info, rng))
    out: list[bytes] = []
    for cut in rng.integers(1, len(good), 20):
        out += [good[: int(cut)], good + b"\x00" * int(cut % 50 + 1)]
    out += [bytes([0xDC, 0xFF, 0xFF]) + b"\xc0" * 10, bytes([0xDF, 0x7F, 0xFF, 0xFF, 0xFF])] * 5
    out += [b"\xa5\xff\xfe\xfd\xfc\xfb", msgpack.packb([[[[[[[[[[1]]]]]]]]]] * 50)] * 5
    out += [
        msgpack.packb({"obs": [msgpack.ExtType(3, b"x" * 100)]}),
        msgpack.packb({"obs": {"k": msgpack.Timestamp(1, 2)}}),
    ]
    for dtype, shape, data in (("<f4", [10**6], b"1234"), ("O", [1], b"12345678"), ("<f4", [-1], b"")):
        out += [msgpack.packb({"obs": {"k": {"__ndarray__": True, "dtype": dtype, "shape": shape, "data": data}}})] * 3
    out += [msgpack.packb({"obs": "x" * int(n), "request_id": "r" * 60}) for n in rng.integers(1000, 200_000, 10)]
    return out


class HostilePeer:
    """A Zenoh session connected to the server at ``endpoint`` that sends :func:`corpus` as queries (to the
    model's predict key) and as observations (from :func:`robots`, waiting for each robot's answer)."""

    def __init__(self, endpoint: str, prefix: str, model: str, wait_s: float = 5.0):
        import zenoh

        from client.zenoh_client import make_config

        self.prefix, self.model, self.wait_s = prefix, model, wait_s
        self.session = zenoh.open(make_config(connect=[endpoint]))
        self._cv = threading.Condition()
        self._answers: dict[str, int] = {}
        self._sub = self.session.declare_subscriber(protocol.zenoh_actions_key(prefix, "*"), self._on_answer)

    def _on_answer(self, sample) -> None:
        robot = str(sample.key_expr).split("/")[-2]
        with self._cv:
            self._answers[robot] = self._answers.get(robot, 0) + 1
            self._cv.notify_all()

    def _query(self, payload: bytes) -> bool:
        """True when the server answered (a chunk or its error map); Zenoh's own ``Timeout`` error is silence."""
        key = protocol.zenoh_predict_key(self.prefix, self.model)
        for r in self.session.get(key, payload=payload, timeout=self.wait_s):
            if r.ok is not None:
                return True
            try:
                return "error" in wire.unpackb(r.err.payload.to_bytes())
            except (wire.WireError, TypeError):
                return False
        return False

    def _stream(self, robot: str, payload: bytes) -> bool:
        with self._cv:
            before = self._answers.setdefault(robot, 0)
        self.session.put(protocol.zenoh_obs_key(self.prefix, robot), payload)
        deadline = time.monotonic() + self.wait_s
        with self._cv:
            while self._answers[robot] == before:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def send(self, payloads: list[bytes], robot_ids: list[str]) -> RepeatResult:
        t0, answered = time.monotonic(), 0
        for i, p in enumerate(payloads):
            answered += self._query(p)
            answered += self._stream(robot_ids[i % len(robot_ids)], p)
        return RepeatResult(answered, 2 * len(payloads) - answered, time.monotonic() - t0)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return int(next(ln for ln in f if ln.startswith("VmRSS")).split()[1]) / 1024


def repeats(peer: HostilePeer, info: protocol.ModelInfo, pid: int, n: int, settle_s: float = 0.5) -> Iterator[tuple]:
    """Send the corpus ``n`` times (repeat k with seed k); yield (repeat, RSS MB after it, RepeatResult), repeat 0
    being the idle server."""
    time.sleep(settle_s)
    yield 0, rss_mb(pid), None
    for k in range(1, n + 1):
        payloads = corpus(info, seed=k)
        result = peer.send(payloads, robots(seed=k, n=len(payloads)))
        time.sleep(settle_s)
        yield k, rss_mb(pid), result
