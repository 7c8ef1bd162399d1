"""Zenoh transport (DESIGN.md §6), in the server process, opened in the app's lifespan and always closed.

* ``<prefix>/models/<name>/predict``: one queryable per served model (re-declared on reload); the query
  payload is the msgpack predict request, the reply the msgpack response, an error the error map sent
  with ``reply_err``;
* ``<prefix>/replicas/<server_id>/models/<name>/predict``: the same, on this replica only, for clients that
  choose the replica themselves (``ZenohPolicyClient(failover=True)``);
* ``<prefix>/robots/<robot_id>/obs`` -> ``<prefix>/robots/<robot_id>/actions``: a subscriber takes each
  observation (the same request map, optionally with ``"model"``; default model otherwise) and the
  server publishes the response or the error map on the robot's actions key.  Only the newest
  observation of a robot matters: one still queued when the next arrives is dropped, not computed;
* ``<prefix>/servers/<server_id>``: this replica's liveliness token.

The session's mode, endpoints, TLS, user/password and access control come from the standard Zenoh
JSON5 config file named by ``DPAG_ZENOH_CONFIG``; without one the session is a peer listening on
``tcp/127.0.0.1:7447`` with multicast scouting off (``server.zenoh_config``).
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Future
from functools import partial
from typing import TYPE_CHECKING

from client import protocol, wire
from server import service
from server.config import Settings
from server.errors import ApiError
from server.metrics import Metrics
from server.registry import ModelEntry, Registry
from server.zenoh_config import make_config

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger("dpag.server")


class ZenohTransport:
    def __init__(self, settings: Settings, registry: Registry, metrics: Metrics):
        self.settings = settings
        self.registry = registry
        self.metrics = metrics
        self.prefix = settings.zenoh_prefix
        self.session: zenoh.Session | None = None
        self.error: str | None = None
        self._queryables: dict[str, tuple[zenoh.Queryable, ...]] = {}  # predict, this replica's predict, info
        self._subscriber: zenoh.Subscriber | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._lock = threading.Lock()
        self._latest: dict[str, Future] = {}
        # robot -> the number of its newest observation (counted as they arrive): one validated on the decode pool
        # after a newer one arrived is dropped, so a robot is never answered for a stale frame
        self._arrived: dict[str, int] = {}
        self._closing = False

    @property
    def up(self) -> bool:
        return self.session is not None and self.error is None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        import zenoh

        try:
            self.session = session = zenoh.open(make_config(self.settings))
            token = protocol.zenoh_server_token(self.prefix, self.settings.server_id)
            self._token = session.liveliness().declare_token(token)
            self._subscriber = session.declare_subscriber(protocol.zenoh_obs_key(self.prefix, "*"), self._on_obs)
            self.sync(self.registry.entries)
        except Exception as e:  # noqa: BLE001 - zenoh raises ZError for bad configs/endpoints
            self.error = f"{type(e).__name__}: {e}"
            log.error("Zenoh transport did not open: %s", self.error)
            self.close()
            self.error = self.error or "closed"

    def sync(self, entries: dict[str, ModelEntry]) -> None:
        """Declare a queryable per served model, undeclare those of models no longer served."""
        with self._lock:
            if self.session is None or self._closing:
                return
            for name in list(self._queryables):
                if name not in entries:
                    for q in self._queryables.pop(name):
                        q.undeclare()
            for name in entries:
                if name not in self._queryables:
                    predict_keys = (
                        protocol.zenoh_predict_key(self.prefix, name),
                        protocol.zenoh_replica_predict_key(self.prefix, self.settings.server_id, name),
                    )
                    info_key = protocol.zenoh_info_key(self.prefix, name)
                    self._queryables[name] = (
                        *(
                            self.session.declare_queryable(k, partial(self._on_query, name, k), complete=True)
                            for k in predict_keys
                        ),
                        self.session.declare_queryable(info_key, partial(self._on_info, name), complete=True),
                    )

    def stop_intake(self) -> None:
        """Stop taking queries and observations (first step of shutdown); the session stays open to answer."""
        with self._lock:
            self._closing = True
            for declared in self._queryables.values():
                for q in declared:
                    q.undeclare()
            self._queryables.clear()
            if self._subscriber is not None:
                self._subscriber.undeclare()
                self._subscriber = None

    def close(self) -> None:
        self.stop_intake()
        with self._lock:
            if self._token is not None:
                try:
                    self._token.undeclare()
                except Exception:  # noqa: BLE001 - already gone with the session
                    pass
                self._token = None
            if self.session is not None:
                self.session.close()
                self.session = None

    # ------------------------------------------------------------------ handlers (zenoh threads)
    def _decode(self, payload) -> object:
        if payload is None:
            return service.decode(b"", "msgpack", self.settings)
        service.refuse_oversized(len(payload), self.settings)  # before copying it out of Zenoh's buffers
        return service.decode(payload.to_bytes(), "msgpack", self.settings)

    def _deadline(self) -> float:
        return time.monotonic() + self.settings.request_timeout_ms / 1000.0

    def _on_info(self, name: str, query) -> None:
        """The model's info map (as ``GET /v1/models/{name}``), so a Zenoh-only robot needs no HTTP."""
        key = protocol.zenoh_info_key(self.prefix, name)
        try:
            query.reply(key, wire.packb(service.model_info(self.registry.get(name), self.settings)))
        except ApiError as e:
            query.reply_err(wire.packb(e.body()))
        except Exception:  # noqa: BLE001 - the session may be closing
            log.exception("zenoh info query on %s failed", key)

    def _on_query(self, name: str, key: str, query) -> None:
        t0 = time.perf_counter()
        obj = None
        try:
            obj = self._decode(query.payload)
            if service.carries_jpeg(obj):  # decoded on the decode pool: this callback thread serves other peers
                self.registry.decoder.run(self._answer_query, name, key, query, obj, t0)
                return
        except ApiError as e:
            self._finish_err(query, e, name, service.early_request_id(obj), t0)
            return
        except Exception as e:  # noqa: BLE001 - never leave a query hanging
            log.exception("zenoh query on %s failed", key)
            self._finish_err(query, ApiError("internal", f"internal error: {type(e).__name__}"), name, None, t0)
            return
        self._answer_query(name, key, query, obj, t0)

    def _answer_query(self, name: str, key: str, query, obj: object, t0: float) -> None:
        rid = None
        try:
            rid = service.early_request_id(obj)
            entry, job, fut = service.submit(self.registry, name, obj, "zenoh", self._deadline())
        except ApiError as e:
            self._finish_err(query, e, name, rid, t0)
            return
        except Exception as e:  # noqa: BLE001 - never leave a query hanging
            log.exception("zenoh query on %s failed", key)
            self._finish_err(query, ApiError("internal", f"internal error: {type(e).__name__}"), name, rid, t0)
            return
        rid, ts = job.request_id, job.obs_timestamp
        del job  # the callback must not hold the job (see service.response)

        def done(f: Future) -> None:
            try:
                res = f.result()
            except ApiError as e:
                self._finish_err(query, e, name, rid, t0)
                return
            except BaseException as e:  # noqa: BLE001 - cancelled or inference crash
                self._finish_err(query, ApiError("cancelled", f"not computed: {type(e).__name__}"), name, rid, t0)
                return
            try:
                query.reply(key, wire.packb(service.response(entry, rid, ts, res, t0)))
            except Exception as e:  # noqa: BLE001 - the querier or the session went away
                log.debug("zenoh reply for %s lost: %s", rid, e)
            finally:
                _drop(query)
            self._record(name, 200, t0, rid)

        fut.add_done_callback(done)

    def _finish_err(self, query, e: ApiError, name: str, rid: str | None, t0: float) -> None:
        try:
            query.reply_err(wire.packb(e.body(rid)))
        except Exception as ex:  # noqa: BLE001
            log.debug("zenoh error reply lost: %s", ex)
        finally:
            _drop(query)
        self._record(self._label(name), e.status, t0, rid, e.message)

    def _label(self, name: str | None) -> str:
        """The metrics' model label for a request that failed before it reached a model: a served model's name,
        else "_unknown" (a peer's own text would grow the label set without bound)."""
        return name if name in self.registry.entries else "_unknown"

    def _record(self, model: str, status: int | str, t0: float, rid: str | None, msg: str = "") -> None:
        dt = time.perf_counter() - t0
        self.metrics.observe_request(model, "zenoh", status, dt)
        log.debug("zenoh predict model=%s status=%s request_id=%s %.2f ms %s", model, status, rid, dt * 1000, msg)

    def _on_obs(self, sample) -> None:
        t0 = time.perf_counter()
        robot = str(sample.key_expr).split("/")[-2]
        out_key = protocol.zenoh_actions_key(self.prefix, robot)
        obj, seq = None, None
        try:
            obj = self._decode(sample.payload)
            with self._lock:
                seq = self._arrived[robot] = self._arrived.get(robot, 0) + 1
            if service.carries_jpeg(obj):  # decoded on the decode pool, as a query is
                self.registry.decoder.run(self._answer_obs, robot, out_key, obj, t0, seq)
                return
        except ApiError as e:
            rid = service.early_request_id(obj)
            self._publish(out_key, e.body(rid))
            self._record("_unknown", e.status, t0, rid, e.message)
            if seq is not None:  # the decode pool was full
                self._settle(robot, seq)
            return
        except Exception as e:  # noqa: BLE001 - a bug must still answer in the error shape
            log.exception("zenoh observation on %s failed", sample.key_expr)
            self._publish(out_key, ApiError("internal", f"internal error: {type(e).__name__}").body(None))
            self._record("_unknown", 500, t0, None)
            return
        self._answer_obs(robot, out_key, obj, t0, seq)

    def _settle(self, robot: str, seq: int) -> None:
        """Forget the robot once its newest observation is answered (robot ids do not pile up)."""
        with self._lock:
            if self._arrived.get(robot) == seq:
                del self._arrived[robot]

    def _answer_obs(self, robot: str, out_key: str, obj: object, t0: float, seq: int) -> None:
        rid = None
        name = None
        try:
            rid = service.early_request_id(obj)
            with self._lock:
                stale = self._arrived.get(robot) != seq
            if stale:
                self._record(self._label(None), "superseded", t0, rid)
                return
            if isinstance(obj, dict):
                name = obj.pop("model", None)
                if name is not None and not isinstance(name, str):
                    raise ApiError("invalid_request", f"field 'model' must be a model name, got {type(name).__name__}")
            entry, job, fut = service.submit(self.registry, name, obj, "zenoh", self._deadline())
        except ApiError as e:
            self._publish(out_key, e.body(rid))
            self._record(self._label(name), e.status, t0, rid, e.message)
            self._settle(robot, seq)
            return
        except Exception as e:  # noqa: BLE001 - a bug must still answer in the error shape
            log.exception("zenoh observation for robot %s failed", robot)
            self._publish(out_key, ApiError("internal", f"internal error: {type(e).__name__}").body(rid))
            self._record(self._label(name), 500, t0, rid)
            self._settle(robot, seq)
            return
        with self._lock:
            stale = self._arrived.get(robot) != seq  # a newer frame arrived while this one was validated
            prev = None if stale else self._latest.get(robot)
            if not stale:
                self._latest[robot] = fut
        rid, ts = job.request_id, job.obs_timestamp
        del job  # the callback must not hold the job (see service.response)
        if stale:
            fut.cancel()
            self._record(entry.name, "superseded", t0, rid)
            return
        if prev is not None and prev.cancel():
            log.debug("robot %s: dropped a queued observation superseded by request %s", robot, rid)

        def done(f: Future) -> None:
            with self._lock:
                if self._latest.get(robot) is f:
                    del self._latest[robot]
            if f.cancelled():
                self._record(entry.name, "superseded", t0, rid)
                return
            try:
                res = f.result()
            except ApiError as e:
                self._publish(out_key, e.body(rid))
                self._record(entry.name, e.status, t0, rid, e.message)
                return
            finally:
                self._settle(robot, seq)
            self._publish(out_key, service.response(entry, rid, ts, res, t0))
            self._record(entry.name, 200, t0, rid)

        fut.add_done_callback(done)

    def _publish(self, key: str, msg: dict) -> None:
        import zenoh

        s = self.session
        if s is None:
            return
        try:
            # actions are reliable: block rather than drop under congestion (a robot waits for them)
            s.put(key, wire.packb(msg), congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        except Exception as e:  # noqa: BLE001 - session closing
            log.debug("zenoh publish on %s lost: %s", key, e)


def _drop(query) -> None:
    try:
        query.drop()
    except Exception:  # noqa: BLE001 - already finalised
        pass
