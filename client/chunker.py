"""ActionChunker: run action chunks from any policy in a control loop that never stalls.

The control loop calls ``act(obs)`` once per tick (at ``control_hz``) with the *current single-step*
observation ``{key: array of the per-step shape}``. The chunker

* stacks the last ``n_obs_steps`` observations into ``(n_obs_steps, *shape)`` per key (padding by repeating
  the oldest one at the start of an episode, as Diffusion Policy does); callers never stack;
* asks the policy for a chunk in a background thread as soon as the current chunk has ``prefetch_ticks`` or
  fewer actions left (``prefetch_ticks=0``: only once it has run out), one request in flight at a time;
* aligns a chunk by ticks: the chunk answering the observation of tick ``k`` serves ticks
  ``k .. k + n_action_steps - 1`` with the rows ``client.protocol.executed_rows`` names (row
  ``n_obs_steps - 1`` for tick ``k``, the rule every loop shares), so the actions that went stale while the
  request was in flight are dropped, and a chunk that arrives after its window is dropped whole;
* without ensembling switches to the newest chunk as soon as it arrives; with ``ensemble_m`` set it blends
  every chunk that covers the tick with ACT's temporal-ensembling weights ``w_i = exp(-m * i)``
  (``i = 0`` the oldest chunk); with ``blend_new`` set it folds them oldest first, ``a = (1 - w) a + w new``
  (LeRobot's ``weighted_average`` aggregate is ``blend_new=0.7``);
* with ``inpaint=True`` (real-time chunking) sends, with each request, the actions of the current chunk that
  will still run before the answer can arrive (``prefix_actions``; d estimated from its own measured round
  trips, in ticks, rounded up, at least 1, or ``prefix_ticks`` when given; at most what the chunk still covers
  and ``n_action_steps - 1``).
  The server fixes the answer's first d executed rows to them, so the switch to the new chunk has no jump;
* when no chunk covers the tick (server unreachable, failing or late) falls back: ``fallback="hold"`` (the
  default, position control) holds the last commanded action (``hold_action`` — an array or
  ``callable(obs)`` — gives the target before any action was ever commanded, else ``act`` returns ``None``
  then); ``fallback="zero"`` (velocity control) commands zeros of the action's size. It reports it
  (``holding``, ``last_error``, ``stats()``), keeps asking with bounded backoff, and resumes with the first
  fresh chunk;
* refuses a chunk from another model or version than the episode's first (when the policy records
  ``last_response`` with ``model``/``version``, as both clients do): a ``ModelChanged`` error, the fallback,
  counted in ``stats()["model_changes_refused"]``, until ``reset()``;
* never blocks longer than ``max_wait_s`` (< one period): when the tick has no action but a request is in
  flight, ``act`` waits up to ``max_wait_s`` for it, then holds.

Ticks are counted by ``act`` calls; the loop is expected to call it once per period. ``reset()`` starts a new
episode (history, chunks and tick count cleared; an answer still in flight for the old episode is discarded).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import PolicyError
from .protocol import executed_rows

FALLBACKS = ("hold", "zero")


class ModelChanged(PolicyError):
    """A chunk came from another model or version than the episode started with; it is not executed."""


@dataclass(frozen=True)
class TickInfo:
    """What one ``act`` call did.

    source: "chunk" (served from one chunk), "ensemble" (several chunks blended), "hold" (last target held),
            "zero" (fallback="zero": zeros commanded), or "none" (nothing to fall back to yet: ``act`` returned
            None).
    obs_tick / index: for "chunk", the tick whose observation produced the chunk and the step within the
            chunk's executed window (``tick - obs_tick``); for "ensemble" those of the newest chunk.
    waited_s: how long ``act`` waited for an in-flight answer; act_s: the whole call.
    """

    tick: int
    source: str
    obs_tick: int | None
    index: int | None
    n_chunks: int
    waited_s: float
    act_s: float


@dataclass
class _Chunk:
    cid: int
    obs_tick: int
    actions: np.ndarray  # (n_exec, action_dim): row i is the action for tick obs_tick + i

    @property
    def end_tick(self) -> int:  # exclusive
        return self.obs_tick + len(self.actions)


class ActionChunker:
    def __init__(
        self,
        policy: Any,
        n_action_steps: int,
        control_hz: float,
        *,
        n_obs_steps: int = 1,
        prefetch_ticks: int | None = None,
        ensemble_m: float | None = None,
        max_wait_s: float | None = None,
        retry_backoff_s: tuple[float, float] = (0.05, 1.0),
        hold_action: np.ndarray | Callable[[dict], np.ndarray] | None = None,
        predict_kwargs: dict | None = None,
        inpaint: bool = False,
        prefix_ticks: int | None = None,
        blend_new: float | None = None,
        fallback: str = "hold",
    ):
        if not hasattr(policy, "predict"):
            raise TypeError(f"policy must have a predict(obs) method, got {type(policy).__name__}")
        if int(n_action_steps) < 1:
            raise ValueError(f"n_action_steps must be >= 1, got {n_action_steps}")
        if not control_hz > 0:
            raise ValueError(f"control_hz must be > 0, got {control_hz}")
        if int(n_obs_steps) < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.policy = policy
        self.n_action_steps = int(n_action_steps)
        self.control_hz = float(control_hz)
        self.period_s = 1.0 / self.control_hz
        self.n_obs_steps = int(n_obs_steps)
        self.prefetch_ticks = self.n_action_steps // 2 if prefetch_ticks is None else int(prefetch_ticks)
        if not 0 <= self.prefetch_ticks < self.n_action_steps:
            raise ValueError(
                f"prefetch_ticks must be in [0, n_action_steps={self.n_action_steps}), got {prefetch_ticks}"
            )
        if ensemble_m is not None and not (math.isfinite(ensemble_m) and ensemble_m >= 0):
            raise ValueError(f"ensemble_m must be a finite number >= 0 or None, got {ensemble_m}")
        self.ensemble_m = None if ensemble_m is None else float(ensemble_m)
        self.max_wait_s = 0.5 * self.period_s if max_wait_s is None else float(max_wait_s)
        if not 0 <= self.max_wait_s < self.period_s:
            raise ValueError(f"max_wait_s must be in [0, one period = {self.period_s:.4f} s), got {max_wait_s}")
        lo, hi = retry_backoff_s
        if not 0 < lo <= hi:
            raise ValueError(f"retry_backoff_s must be (min, max) with 0 < min <= max, got {retry_backoff_s}")
        self.retry_backoff_s = (float(lo), float(hi))
        self.hold_action = hold_action
        self.predict_kwargs = dict(predict_kwargs or {})
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        self.fallback = fallback
        if blend_new is not None and not 0 < blend_new <= 1:
            raise ValueError(f"blend_new must be in (0, 1] or None, got {blend_new}")
        if blend_new is not None and self.ensemble_m is not None:
            raise ValueError("ensemble_m and blend_new are alternative ways to blend; give one")
        self.blend_new = None if blend_new is None else float(blend_new)
        if inpaint and (self.ensemble_m is not None or self.blend_new is not None):
            raise ValueError("inpaint and blending are alternatives: a blended action is not a chunk's prefix")
        if prefix_ticks is not None and int(prefix_ticks) < 1:
            raise ValueError(f"prefix_ticks must be >= 1 or None (estimate from round trips), got {prefix_ticks}")
        self.inpaint = bool(inpaint)
        self.prefix_ticks = None if prefix_ticks is None else int(prefix_ticks)
        self._rtts: deque = deque(maxlen=8)  # seconds, the last round trips (kept across episodes)
        self._action_dim: int | None = None  # known from the first chunk or action

        self._cond = threading.Condition()
        self._worker: threading.Thread | None = None
        self._closed = False
        self._request: tuple | None = None  # (epoch, obs_tick, stacked_obs, prefix | None) waiting for the worker
        self._result: tuple | None = None  # (epoch, obs_tick, actions | None, error | None, source | None)
        self._busy_epoch: int | None = None  # epoch of the request the worker is running
        self._epoch = 0
        self._next_cid = 0
        self.reset()

    # ------------------------------------------------------------------ episode state
    def reset(self) -> None:
        """Start a new episode: clear history, chunks, hold state and counters."""
        with self._cond:
            self._epoch += 1  # an answer still in flight belongs to the old episode and is dropped
            self._result = None
            self._request = None
        self._tick = 0
        self._history: deque = deque(maxlen=self.n_obs_steps)
        self._chunks: list[_Chunk] = []
        self._last_action: np.ndarray | None = None
        self._retry_at = 0.0
        self._backoff = self.retry_backoff_s[0]
        self.last_error: BaseException | None = None
        self.last_step: TickInfo | None = None
        self.hold_since_tick: int | None = None
        self._source: tuple | None = None  # (model, version) of the episode's first chunk
        self._counts: dict[str, float] = dict(
            ticks=0,
            chunk_ticks=0,
            ensemble_ticks=0,
            hold_ticks=0,
            zero_ticks=0,
            none_ticks=0,
            requests=0,
            chunks_received=0,
            chunks_stale=0,
            actions_dropped_stale=0,
            errors=0,
            holds=0,
            model_changes_refused=0,
            prefix_rows_sent=0,
            max_act_s=0.0,
        )
        self._arrival_ticks: deque = deque(maxlen=1000)

    @property
    def tick(self) -> int:
        """Index of the next ``act`` call within the episode."""
        return self._tick

    @property
    def requests_sent(self) -> int:
        """Requests handed to the policy in this episode (warm-up included)."""
        return int(self._counts["requests"])

    @property
    def in_flight(self) -> bool:
        """True while a request is queued or running, or its answer is not yet taken by ``act``."""
        with self._cond:
            return self._request is not None or self._busy_epoch is not None or self._result is not None

    def wait_answer(self, timeout_s: float) -> bool:
        """Block until the answer of the request in flight is ready for the next ``act`` (True), or timeout.

        For tests and start-up code; a control loop never calls it.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._result is None and (self._request is not None or self._busy_epoch is not None):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return self._result is not None

    @property
    def holding(self) -> bool:
        """True while the loop is holding (the last tick had no chunk covering it)."""
        return self.hold_since_tick is not None

    def stats(self) -> dict:
        """Counters of the episode so far; ``fresh_fraction`` = ticks served from a chunk / ticks."""
        c: dict[str, Any] = dict(self._counts)
        ticks = max(c["ticks"], 1)
        c["fresh_fraction"] = (c["chunk_ticks"] + c["ensemble_ticks"]) / ticks
        c["hold_fraction"] = (c["hold_ticks"] + c["zero_ticks"] + c["none_ticks"]) / ticks
        arr = np.asarray(self._arrival_ticks, dtype=np.float64)
        c["arrival_age_ticks_mean"] = float(arr.mean()) if arr.size else float("nan")
        c["arrival_age_ticks_max"] = int(arr.max()) if arr.size else 0
        c["holding"] = self.holding
        c["last_error"] = None if self.last_error is None else repr(self.last_error)
        return c

    # ------------------------------------------------------------------ the tick
    def act(self, obs: dict) -> np.ndarray | None:
        """One control tick: return the action to command now (never blocks longer than ``max_wait_s``)."""
        t0 = time.perf_counter()
        tick = self._tick
        self._push_obs(obs)
        self._collect()
        self._drop_expired(tick)
        if self._remaining(tick) <= self.prefetch_ticks:
            self._maybe_submit(tick)

        waited = 0.0
        action, source, chunk, n = self._action_for(tick)
        if action is None and self.max_wait_s > 0 and self.in_flight:
            deadline = t0 + self.max_wait_s
            with self._cond:
                while self._result is None and (self._request is not None or self._busy_epoch is not None):
                    left = deadline - time.perf_counter()
                    if left <= 0:
                        break
                    self._cond.wait(left)
            waited = time.perf_counter() - t0
            if self._collect():
                self._drop_expired(tick)
                action, source, chunk, n = self._action_for(tick)
                if self._remaining(tick) <= self.prefetch_ticks:
                    self._maybe_submit(tick)

        if action is None:
            action = self._fallback_action(obs)
            source = self.fallback if action is not None else "none"
            if self.hold_since_tick is None:
                self.hold_since_tick = tick
                self._counts["holds"] += 1
        else:
            self.hold_since_tick = None
            self._last_action = action
            self._action_dim = len(action)

        self._counts["ticks"] += 1
        self._counts[f"{source}_ticks"] += 1
        act_s = time.perf_counter() - t0
        self._counts["max_act_s"] = max(self._counts["max_act_s"], act_s)
        self.last_step = TickInfo(
            tick=tick,
            source=source,
            obs_tick=None if chunk is None else chunk.obs_tick,
            index=None if chunk is None else tick - chunk.obs_tick,
            n_chunks=n,
            waited_s=waited,
            act_s=act_s,
        )
        self._tick += 1
        return None if action is None else action.copy()

    def warmup(self, obs: dict) -> None:
        """Before the loop starts (this blocks): fetch the first chunk for ``obs``, taken as tick 0's observation.

        Call it right before the first ``act``; it also warms up the server. Raises the policy's error on failure
        (the policy's own timeout bounds it).
        """
        if self._tick != 0:
            raise RuntimeError("warmup() must come before the first act() of an episode (call reset() first)")
        self._push_obs(obs)
        t0 = time.perf_counter()
        actions = self.policy.predict(self._stacked(), **self.predict_kwargs)
        self._rtts.append(time.perf_counter() - t0)
        self._history.clear()
        self._source = self._source_of_last_answer()
        chunk = self._make_chunk(0, actions)
        self._chunks = [chunk]
        self._counts["requests"] += 1
        self._counts["chunks_received"] += 1

    def close(self) -> None:
        """Stop the background thread (an in-flight request is abandoned)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=0.1)

    def __enter__(self) -> ActionChunker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _push_obs(self, obs: dict) -> None:
        if not isinstance(obs, dict) or not obs:
            raise TypeError(f"obs must be a non-empty dict of per-step arrays, got {type(obs).__name__}")
        step = {k: np.array(v, copy=True) for k, v in obs.items()}
        if self._history and set(step) != set(self._history[-1]):
            raise ValueError(f"obs keys changed within an episode: {sorted(self._history[-1])} -> {sorted(step)}")
        if not self._history:
            for _ in range(self.n_obs_steps - 1):
                self._history.append(step)
        self._history.append(step)

    def _stacked(self) -> dict:
        keys = self._history[-1].keys()
        return {k: np.stack([h[k] for h in self._history]) for k in keys}

    def _make_chunk(self, obs_tick: int, actions) -> _Chunk:
        a = np.asarray(actions)
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise ValueError("policy returned non-finite or non-numeric actions; refusing to execute them")
        rows = executed_rows(a, self.n_obs_steps, self.n_action_steps).astype(np.float64)
        self._action_dim = rows.shape[1]
        self._next_cid += 1
        return _Chunk(cid=self._next_cid, obs_tick=obs_tick, actions=rows)

    def _collect(self) -> bool:
        """Take a finished answer (if any) into the chunk list; True when a usable chunk arrived."""
        with self._cond:
            res, self._result = self._result, None
        if res is None:
            return False
        epoch, obs_tick, actions, err, source = res
        if epoch != self._epoch:
            return False
        now = time.monotonic()
        if err is None and source is not None:
            if self._source is None:
                self._source = source
            elif source != self._source:
                self._counts["model_changes_refused"] += 1
                err = ModelChanged(
                    f"chunk from model {source[0]!r} version {source[1]!r}; this episode started "
                    f"with {self._source[0]!r} version {self._source[1]!r}; refused until reset()",
                    code="model_changed",
                )
        if err is None:
            try:
                chunk = self._make_chunk(obs_tick, actions)
            except ValueError as e:
                err = e
        if err is not None:
            self.last_error = err
            self._counts["errors"] += 1
            self._retry_at = now + self._backoff
            self._backoff = min(self._backoff * 2, self.retry_backoff_s[1])
            return False
        self._backoff = self.retry_backoff_s[0]
        self._retry_at = 0.0
        self.last_error = None
        self._counts["chunks_received"] += 1
        age = self._tick - obs_tick  # ticks elapsed since its observation (= actions that went stale)
        self._arrival_ticks.append(age)
        if age >= len(chunk.actions):
            self._counts["chunks_stale"] += 1
            self._counts["actions_dropped_stale"] += len(chunk.actions)
            return False
        self._counts["actions_dropped_stale"] += age
        if self.ensemble_m is None and self.blend_new is None:
            self._chunks = [chunk]
        else:
            self._chunks.append(chunk)
        return True

    def _drop_expired(self, tick: int) -> None:
        self._chunks = [c for c in self._chunks if c.end_tick > tick]

    def _remaining(self, tick: int) -> int:
        """Ticks from ``tick`` on that the newest chunk still covers."""
        if not self._chunks:
            return 0
        c = self._chunks[-1]
        return max(c.end_tick - max(tick, c.obs_tick), 0)

    def _maybe_submit(self, tick: int) -> None:
        if self._closed or time.monotonic() < self._retry_at:
            return
        with self._cond:
            if self._request is not None or self._busy_epoch is not None or self._result is not None:
                return
            prefix = self._prefix(tick) if self.inpaint else None
            self._request = (self._epoch, tick, self._stacked(), prefix)
            self._counts["requests"] += 1
            self._counts["prefix_rows_sent"] += 0 if prefix is None else len(prefix)
            if self._worker is None:
                self._worker = threading.Thread(target=self._run, name="ActionChunker", daemon=True)
                self._worker.start()
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._request is None and not self._closed:
                    self._cond.wait()
                if self._closed or self._request is None:
                    return
                epoch, obs_tick, obs, prefix = self._request
                self._request = None
                self._busy_epoch = epoch
            actions, err, source = None, None, None
            kwargs = self.predict_kwargs if prefix is None else {**self.predict_kwargs, "prefix_actions": prefix}
            t0 = time.perf_counter()
            try:
                actions = self.policy.predict(obs, **kwargs)
                source = self._source_of_last_answer()
            except Exception as e:  # noqa: BLE001 - any failure of the policy means: fall back and report
                err = e
            else:
                self._rtts.append(time.perf_counter() - t0)
            with self._cond:
                self._busy_epoch = None
                if epoch == self._epoch:
                    self._result = (epoch, obs_tick, actions, err, source)
                self._cond.notify_all()

    def _source_of_last_answer(self) -> tuple | None:
        """(model, version) of the policy's last reply, when it records one (both clients do)."""
        reply = getattr(self.policy, "last_response", None)
        if isinstance(reply, dict) and "model" in reply:
            return reply.get("model"), reply.get("version")
        return None

    def prefix_len(self, tick: int) -> int:
        """Rows the request of ``tick`` fixes: the ticks its answer is expected to take (the slowest of the last
        round trips, rounded up to ticks, at least 1), bounded by what the current chunk still covers and by
        ``n_action_steps - 1`` (the new chunk keeps at least one action of its own)."""
        if not self._chunks:
            return 0
        expected = self.prefix_ticks or max(1, math.ceil(max(self._rtts, default=self.period_s) / self.period_s))
        return min(expected, self._remaining(tick), self.n_action_steps - 1)

    def _prefix(self, tick: int) -> np.ndarray | None:
        d = self.prefix_len(tick)
        if d == 0:
            return None
        c = self._chunks[-1]
        start = tick - c.obs_tick
        return c.actions[start : start + d].astype(np.float32)

    def _action_for(self, tick: int):
        covering = [c for c in self._chunks if c.obs_tick <= tick < c.end_tick]
        if not covering:
            return None, None, None, 0
        newest = covering[-1]
        if (self.ensemble_m is None and self.blend_new is None) or len(covering) == 1:
            return newest.actions[tick - newest.obs_tick], "chunk", newest, 1
        if self.blend_new is not None:
            a = covering[0].actions[tick - covering[0].obs_tick]
            for c in covering[1:]:
                a = (1 - self.blend_new) * a + self.blend_new * c.actions[tick - c.obs_tick]
            return a, "ensemble", newest, len(covering)
        m = self.ensemble_m or 0.0  # not None here: the first return caught that
        w = np.exp(-m * np.arange(len(covering)))  # i = 0: the oldest chunk
        rows = np.stack([c.actions[tick - c.obs_tick] for c in covering])
        return (w[:, None] * rows).sum(0) / w.sum(), "ensemble", newest, len(covering)

    def _fallback_action(self, obs: dict) -> np.ndarray | None:
        if self.fallback == "zero":
            return None if self._action_dim is None else np.zeros(self._action_dim)
        if self._last_action is not None:
            return self._last_action
        h = self.hold_action
        if h is None:
            return None
        a = np.asarray(h(obs) if callable(h) else h, dtype=np.float64)
        self._last_action = a
        return a
