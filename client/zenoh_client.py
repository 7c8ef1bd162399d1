"""ZenohPolicyClient: the policy server over Zenoh (DESIGN §6), same interface as ``PolicyClient``.

Two modes:

* query (default): ``predict`` sends the msgpack request as a query to ``<prefix>/models/<model>/predict``
  and decodes the reply (the msgpack response, or the error body as an error reply);
* streaming (``robot_id=...``): ``predict`` publishes the request (with ``"model"`` when one is named; the
  server's default model otherwise) on ``<prefix>/robots/<robot_id>/obs`` and waits for the message with
  the same ``request_id`` on ``<prefix>/robots/<robot_id>/actions`` (the server drops a queued observation
  superseded by a newer one of the same robot: its caller then times out).

With ``failover=True`` (query mode) the client picks the replica itself: it follows the servers' liveliness
tokens (``<prefix>/servers/*``), sends each request to one live replica's own key
(``<prefix>/replicas/<server_id>/models/<model>/predict``), taking them in turn so that many robots spread over
them, and when that replica's token goes away (the process died or closed) before it answered, or it answered
that it did not compute the request (``client.errors.worth_another_replica``), resends the same request, seed
included, to the next one; the caller sees one answer. A replica whose query ended unanswered while its token
still shows is passed over for ``_GONE_REPLICA_SKIP_S`` (its token's removal is on its way). Otherwise nothing
is resent once sent. Before sending,
the client checks that a server matches the key (Zenoh's matching status): while none does, it waits (bounded
by ``timeout_s``) and then raises ``PolicyUnavailable`` — nothing was sent, so waiting for a server to
(re)appear is safe.

zenoh is imported here only (``pip install dpag[zenoh]``); ``import client`` works without it.
Sessions are peers with multicast scouting off by default: give explicit ``connect`` endpoints
(e.g. ``["tcp/127.0.0.1:7447"]``) or a full Zenoh ``config`` (a path to a JSON5 file or a ``zenoh.Config``).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from . import wire
from .base import BasePolicyClient
from .errors import (
    PolicyError,
    PolicyRejected,
    PolicyServerError,
    PolicyTimeout,
    PolicyUnavailable,
    error_from_body,
    worth_another_replica,
)
from .protocol import (
    DEFAULT_ZENOH_PREFIX,
    zenoh_actions_key,
    zenoh_info_key,
    zenoh_obs_key,
    zenoh_predict_key,
    zenoh_replica_predict_key,
    zenoh_server_token,
)
from .stats import LatencyStats, Timing

if TYPE_CHECKING:
    import zenoh

_POLL_S = 0.01
#: failover: how long a replica whose queryable went away, while its liveliness token still shows, is passed
#: over (the token's removal follows through the routers, later under load; a live replica comes back after)
_GONE_REPLICA_SKIP_S = 2.0


def _import_zenoh():
    try:
        import zenoh
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("ZenohPolicyClient needs eclipse-zenoh: pip install 'dpag[zenoh]'") from e
    return zenoh


def make_config(
    connect: Iterable[str] | None = None,
    listen: Iterable[str] | None = None,
    mode: str = "peer",
    multicast_scouting: bool = False,
    config: str | os.PathLike[str] | zenoh.Config | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config``: ``config`` (path or Config) if given, else mode + endpoints with scouting as asked."""
    zenoh = _import_zenoh()
    if config is not None:
        cfg = config if isinstance(config, zenoh.Config) else zenoh.Config.from_file(str(config))
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
    if config is None or connect is not None:
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return cfg


class ZenohPolicyClient(BasePolicyClient):
    """``predict(obs) -> np.ndarray (horizon, action_dim)`` over Zenoh.

    model: the served model's name (the key ``<prefix>/models/<model>/predict``; required in query mode).
    robot_id: streaming mode over ``<prefix>/robots/<robot_id>/{obs,actions}``.
    connect / mode / multicast_scouting / config: how the Zenoh session is opened (see ``make_config``);
    or pass an open ``session`` to share (it is then not closed by ``close()``).
    timeout_s: deadline of one call (waiting for a server, and resending, included).
    failover: choose the replica per request and resend to another when it fails (module docstring).
    """

    def __init__(
        self,
        model: str | None = None,
        *,
        prefix: str = DEFAULT_ZENOH_PREFIX,
        robot_id: str | None = None,
        connect: list[str] | None = None,
        mode: str = "peer",
        multicast_scouting: bool = False,
        config=None,
        session=None,
        timeout_s: float = 5.0,
        stats_window: int = 1000,
        jpeg_quality: int | dict[str, int] | None = None,
        failover: bool = False,
    ):
        self.jpeg_quality = jpeg_quality
        if failover and robot_id is not None:
            raise ValueError("failover=True is for query mode: a streamed observation reaches every replica already")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if robot_id is None and not model:
            raise ValueError("ZenohPolicyClient needs model=<name> (query mode) or robot_id=<id> (streaming mode)")
        for name, v in (("prefix", prefix), ("model", model), ("robot_id", robot_id)):
            if v is not None and (not v or any(c in v for c in "*$?#") or (name != "prefix" and "/" in v)):
                raise ValueError(f"{name} {v!r} is not a valid key-expression chunk")
        self.model = model
        self.prefix = prefix.strip("/")
        self.robot_id = robot_id
        self.timeout_s = float(timeout_s)
        self.stats = LatencyStats(stats_window)
        self.last_timing: Timing | None = None
        self.last_response: dict | None = None
        self._zenoh = _import_zenoh()
        self._own_session = session is None
        self._session = (
            session
            if session is not None
            else self._zenoh.open(
                make_config(connect=connect, mode=mode, multicast_scouting=multicast_scouting, config=config)
            )
        )
        self._lock = threading.Lock()
        self._querier = None
        self._publisher = None
        self._subscriber = None
        self._replies: dict[str, Any] = {}
        self._body_limit: int | None = None  # the server's, from its info map, once looked up
        self._body_limit_known = False
        self.unanswered = 0  # streaming: observations that got no actions in time (dropped or superseded)
        self._waiting: set[str] = set()
        self._cv = threading.Condition()
        self.failover = failover
        self._replicas: list[str] = []  # live server ids, in the order their tokens appeared
        self._skip_until: dict[str, float] = {}  # replicas that went away before their token did: until when
        self._turn = int.from_bytes(os.urandom(2), "little")  # robots start their rounds at different replicas
        self._liveliness = None
        try:
            if failover:
                self._liveliness = self._session.liveliness().declare_subscriber(
                    zenoh_server_token(self.prefix, "*"), self._on_token, history=True
                )
            if robot_id is None:
                assert model is not None  # refused above otherwise
                self.key = zenoh_predict_key(self.prefix, model)
                self._querier = self._session.declare_querier(self.key, timeout=self.timeout_s)
            else:
                self.key = zenoh_obs_key(self.prefix, robot_id)
                self.actions_key = zenoh_actions_key(self.prefix, robot_id)
                self._subscriber = self._session.declare_subscriber(self.actions_key, self._on_actions)
                # observations are latest-wins: under congestion an old one is dropped rather than queued
                # behind a newer one (a robot wants its newest state computed); each drop shows up as an
                # unanswered request (``unanswered``). express: sent at once, not batched.
                self._publisher = self._session.declare_publisher(
                    self.key, congestion_control=self._zenoh.CongestionControl.DROP, express=True
                )
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ public API
    def _exchange(self, req: dict) -> tuple[Any, float]:
        if self._publisher is not None and self.model:
            req["model"] = self.model  # streaming: the server uses its default model without this field
        payload = wire.packb(req)
        deadline = time.monotonic() + self.timeout_s
        with self._lock:
            if self._session is None:
                raise PolicyUnavailable("the Zenoh client is closed", code="closed")
            if not self.failover:
                self._wait_for_server(deadline)
            self._refuse_oversized(len(payload), deadline)
            t0 = time.perf_counter()
            try:
                if self.failover:
                    reply = self._query_replicas(payload, deadline)
                elif self._querier is not None:
                    reply = self._query(payload)
                else:
                    reply = self._stream(payload, req["request_id"], deadline)
            except self._zenoh.ZError as e:  # the session failed under us: typed, never a bare zenoh error
                raise PolicyUnavailable(f"Zenoh error on {self.key}: {e}; not resent", code="connection_lost") from None
            rtt = time.perf_counter() - t0
        return reply, rtt

    def info(self) -> dict:
        """The model's info map from ``<prefix>/models/<model>/info``: the same map as ``GET /v1/models/{name}``
        over HTTP (the model name is needed: in streaming mode, give ``model=``)."""
        if not self.model:
            raise ValueError("info() needs the model's name: create the client with model=...")
        with self._lock:
            if self._session is None:
                raise PolicyUnavailable("the Zenoh client is closed", code="closed")
            return self._fetch_info()

    def _fetch_info(self, timeout_s: float | None = None) -> dict:
        if not self.model:
            raise ValueError("info() needs the model's name: create the client with model=...")
        key = zenoh_info_key(self.prefix, self.model)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        replies = list(self._session.get(key, timeout=timeout_s))
        if not replies:
            raise PolicyUnavailable(f"no server answered {key} within {timeout_s:.3g} s", code="no_server")
        r = replies[0]
        body = wire.unpackb((r.ok or r.err).payload.to_bytes())
        if r.ok is None or not isinstance(body, dict):
            raise error_from_body(None, body)
        return body

    @property
    def replicas(self) -> list[str]:
        """failover: the server ids of the live replicas this client spreads its queries over."""
        with self._cv:
            return list(self._replicas)

    def wait_for_replicas(self, n: int, timeout_s: float) -> list[str]:
        """failover: wait until at least ``n`` replicas are live (or ``timeout_s`` passes); return them."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while len(self._replicas) < n and (left := deadline - time.monotonic()) > 0:
                self._cv.wait(left)
            return list(self._replicas)

    def health(self) -> dict:
        """``{"live": any server replica alive, "ready": a server matches our key, "servers": [...]}``."""
        servers = self._servers()
        return {"live": bool(servers), "ready": self._matching(), "servers": servers}

    def close(self) -> None:
        for ent in (self._querier, self._publisher, self._subscriber, self._liveliness):
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - already closed with the session
                    pass
        self._querier = self._publisher = self._subscriber = self._liveliness = None
        if self._own_session and self._session is not None:
            self._session.close()
        self._session = None

    # ------------------------------------------------------------------ internals
    def _matching(self) -> bool:
        ent = self._querier if self._querier is not None else self._publisher
        return ent is not None and bool(ent.matching_status.matching)

    def _servers(self) -> list[str]:
        out = []
        for r in self._session.liveliness().get(zenoh_server_token(self.prefix, "*"), timeout=min(self.timeout_s, 1.0)):
            if r.ok is not None:
                out.append(str(r.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(out)

    def _refuse_oversized(self, n_bytes: int, deadline: float) -> None:
        """A request over the server's body limit (from its info map, read once) is refused here, unsent: Zenoh
        drops a message above the server's cap (twice the limit) without any answer. Without a model name, or
        with a server whose info has no limit or does not answer it, nothing is checked."""
        if not self._body_limit_known:
            self._body_limit_known = True
            try:
                left = max(deadline - time.monotonic(), 1e-3)  # the request's own deadline bounds the lookup
                self._body_limit = self._fetch_info(left).get("max_body_bytes") if self.model else None
            except PolicyError:  # a server without the info key: the request goes as before, unchecked
                self._body_limit = None
        if self._body_limit is not None and n_bytes > self._body_limit:
            raise PolicyRejected(
                f"the request is {n_bytes} bytes, over the server's limit of {self._body_limit} bytes; not sent",
                code="payload_too_large",
                status=413,
                detail={"limit": self._body_limit},
            )

    def _wait_for_server(self, deadline: float) -> None:
        while not self._matching():
            if time.monotonic() + _POLL_S >= deadline:
                raise PolicyUnavailable(f"no Zenoh server answers on {self.key} (nothing was sent)", code="unreachable")
            time.sleep(_POLL_S)

    def _on_token(self, sample) -> None:
        server_id = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cv:
            self._skip_until.pop(server_id, None)
            if sample.kind == self._zenoh.SampleKind.PUT and server_id not in self._replicas:
                self._replicas.append(server_id)
            elif sample.kind == self._zenoh.SampleKind.DELETE and server_id in self._replicas:
                self._replicas.remove(server_id)
            self._cv.notify_all()

    def _next_replica(self, deadline: float) -> str:
        """The next live replica in turn; waits (bounded by the deadline) while there is none."""
        with self._cv:
            while not self._replicas:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise PolicyUnavailable(
                        f"no live server replica under {zenoh_server_token(self.prefix, '*')}", code="unreachable"
                    )
                self._cv.wait(left)
            now = time.monotonic()
            in_turn = [r for r in self._replicas if self._skip_until.get(r, 0.0) <= now] or self._replicas
            self._turn += 1
            return in_turn[self._turn % len(in_turn)]

    def _query_replicas(self, payload: bytes, deadline: float) -> Any:
        """Send to one replica; resend to the next when it dies or declines before answering, until the deadline."""
        assert self.model is not None  # query mode
        while True:
            replica = self._next_replica(deadline)
            try:
                key = zenoh_replica_predict_key(self.prefix, replica, self.model)
                return self._query_replica(key, replica, payload, deadline)
            except PolicyError as e:
                if not worth_another_replica(e) or time.monotonic() >= deadline:
                    raise
                self.resent += 1
                with self._cv:  # a replica that declined but is still live: give the others their turn first
                    if replica in self._replicas and len(self._replicas) == 1:
                        self._cv.wait(min(0.05, max(deadline - time.monotonic(), 0)))

    def _query_replica(self, key: str, replica: str, payload: bytes, deadline: float) -> Any:
        """One query to one replica, abandoned as soon as its liveliness token goes."""
        replies: list = []
        finished = threading.Event()

        def on_reply(reply) -> None:
            sample = reply.ok if reply.ok is not None else reply.err
            with self._cv:
                replies.append((reply.ok is not None, sample.payload.to_bytes()))
                self._cv.notify_all()

        def on_done() -> None:
            finished.set()
            with self._cv:
                self._cv.notify_all()

        left = max(deadline - time.monotonic(), 1e-3)
        self._session.get(key, self._zenoh.handlers.Callback(on_reply, on_done), payload=payload, timeout=left)
        with self._cv:
            while not replies and not finished.is_set() and replica in self._replicas:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
            got = list(replies)
        for ok, data in got:
            if ok:
                return _unpack(data)
        if got:
            return self._error_reply(got[0][1], key)
        if replica not in self._replicas or finished.is_set() and time.monotonic() < deadline:
            with self._cv:
                if replica in self._replicas:
                    self._skip_until[replica] = time.monotonic() + _GONE_REPLICA_SKIP_S
            raise PolicyUnavailable(f"replica {replica} went away before answering {key}", code="connection_lost")
        raise PolicyTimeout(f"no reply on {key} within {self.timeout_s:.3f} s", code="client_timeout")

    def _query(self, payload: bytes) -> Any:
        ok = err = None
        assert self._querier is not None  # query mode
        for r in self._querier.get(payload=payload):
            if r.ok is not None:
                ok = r.ok.payload.to_bytes()
                break
            err = r.err.payload.to_bytes()
        if ok is not None:
            return _unpack(ok)
        if err is None:
            raise PolicyUnavailable(f"no reply on {self.key}: the server went away; not resent", code="connection_lost")
        return self._error_reply(err, self.key)

    def _error_reply(self, err: bytes, key: str) -> Any:
        """Raise the typed error of an error reply (our error map, or Zenoh's own text)."""
        try:
            body = wire.unpackb(err)
        except wire.WireError:
            text = err.decode("utf-8", "replace")
            if "timeout" in text.lower():
                raise PolicyTimeout(
                    f"no reply on {key} within {self.timeout_s:.3f} s; not resent", code="client_timeout"
                ) from None
            raise PolicyServerError(f"error reply on {key}: {text[:200]}", code="bad_response") from None
        raise error_from_body(None, body)

    def _stream(self, payload: bytes, request_id: str, deadline: float) -> Any:
        with self._cv:
            self._waiting.add(request_id)
        try:
            assert self._publisher is not None  # streaming mode
            self._publisher.put(payload)
            with self._cv:
                while request_id not in self._replies:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self.unanswered += 1
                        raise PolicyTimeout(
                            f"no actions on {self.actions_key} for request {request_id} within "
                            f"{self.timeout_s:.3f} s; not resent",
                            code="client_timeout",
                        )
                    self._cv.wait(left)
                reply = self._replies.pop(request_id)
        finally:
            with self._cv:
                self._waiting.discard(request_id)
                self._replies.pop(request_id, None)
        if isinstance(reply, dict) and "error" in reply:
            raise error_from_body(None, reply)
        return reply

    def _on_actions(self, sample) -> None:
        try:
            msg = wire.unpackb(sample.payload.to_bytes())
        except wire.WireError:
            return  # not a message of ours: ignore (another publisher on the key)
        if not isinstance(msg, dict):
            return
        rid = msg.get("request_id")
        if rid is None and isinstance(msg.get("error"), dict):
            rid = (
                (msg["error"].get("detail") or {}).get("request_id")
                if isinstance(msg["error"].get("detail"), dict)
                else None
            )
        with self._cv:
            if rid in self._waiting:
                self._replies[rid] = msg
                self._cv.notify_all()


def _unpack(data: bytes) -> Any:
    try:
        return wire.unpackb(data)
    except wire.WireError as e:
        raise PolicyServerError(f"undecodable Zenoh reply: {e}", code="bad_response") from None
