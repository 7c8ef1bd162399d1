"""The robot loop: run an episode against any chunk policy (`predict(obs) -> (horizon, action_dim)`).

`Episode` does one control tick at a time and keeps the observation history a policy sees, so a
tick-based controller (e.g. client.ActionChunker's `act(obs)` once per tick) reuses it directly:

    ep = Episode(env, seed=0, n_obs_steps=2)
    while not ep.done:
        ep.tick(some_policy_action(ep.obs_stack()))
    ep.metrics

`run_episode` is the chunked loop (Diffusion Policy style): ask the policy for a chunk, execute the
`n_action_steps` rows that `client.protocol.executed_rows` names (from row `n_obs_steps - 1`, the newest
observation's action), ask again. The simulation waits for each chunk: the policy's quality without latency.

`run_wall_episode` runs a `client.ActionChunker` at `control_hz` of wall-clock time, as a robot does: each tick asks
the chunker for an action (it never waits longer than part of a tick), steps the simulation by one control
period, then sleeps to the next tick's deadline; a tick that overran its period is counted and the schedule
restarts from that moment. Server latency costs ticks exactly as on a real robot (`python -m sim_robot.run`).

`run_delayed_episode` runs a `client.ActionChunker` as a robot does (it never waits for the server), with
the latency counted in control ticks instead of wall time: the answer to a request sent during tick k is
held back until tick k + 1 + delay_ticks. The outcome does not depend on the machine's speed (only on the
episode seed and the server's noise draws), so asynchronous execution schemes can be compared on a slow machine.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from client import ActionChunker, LatencyStats
from client.protocol import executed_rows

from .base import UR5Env


class Episode:
    def __init__(
        self,
        env: UR5Env,
        seed: int | None = None,
        n_obs_steps: int = 2,
        record_frames: bool = False,
        frame_size: tuple[int, int] = (240, 320),
        frame_camera: str = "scene",
    ):
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.env = env
        self.n_obs_steps = n_obs_steps
        self.record_frames = record_frames
        self.frame_size = frame_size
        self.frame_camera = frame_camera
        self.obs, self.info = env.reset(seed=seed)
        # Pad by repeating the first observation at the episode start (Diffusion Policy's convention).
        self.history: deque = deque([self.obs] * n_obs_steps, maxlen=n_obs_steps)
        self.frames: list[np.ndarray] = []
        self.steps = 0
        self.total_reward = 0.0
        self.done = False
        self.terminated = self.truncated = False
        if record_frames:
            self.frames.append(env.render(frame_camera, frame_size))

    def obs_stack(self) -> dict[str, np.ndarray]:
        """key -> (n_obs_steps, *shape), oldest first."""
        return {k: np.stack([o[k] for o in self.history]) for k in self.obs}

    def tick(self, action: ArrayLike) -> bool:
        """Execute one action (one control period). Returns True when the episode has ended."""
        if self.done:
            raise RuntimeError("the episode has ended; start a new Episode")
        self.obs, reward, self.terminated, self.truncated, self.info = self.env.step(action)
        self.history.append(self.obs)
        self.steps += 1
        self.total_reward += float(reward)
        self.done = self.terminated or self.truncated
        if self.record_frames:
            self.frames.append(self.env.render(self.frame_camera, self.frame_size))
        return self.done

    @property
    def metrics(self) -> dict:
        if not self.done:
            raise RuntimeError("metrics are available once the episode has ended")
        return dict(self.info["metrics"])


def run_episode(
    env: UR5Env,
    policy: Any,
    seed: int | None = None,
    n_obs_steps: int = 2,
    n_action_steps: int = 8,
    record_frames: bool = False,
    frame_size: tuple[int, int] = (240, 320),
) -> dict:
    """Run one episode with a chunk policy; returns its metrics (plus "frames" when record_frames)."""
    if n_action_steps < 1:
        raise ValueError(f"n_action_steps must be >= 1, got {n_action_steps}")
    if hasattr(policy, "reset"):
        policy.reset()
    ep = Episode(env, seed=seed, n_obs_steps=n_obs_steps, record_frames=record_frames, frame_size=frame_size)
    while not ep.done:
        chunk = np.asarray(policy.predict(ep.obs_stack()))
        if chunk.ndim != 2 or chunk.shape[1] != env.action_dim:
            raise ValueError(f"policy.predict must return (horizon, {env.action_dim}), got shape {chunk.shape}")
        for a in executed_rows(chunk, n_obs_steps, n_action_steps):
            if ep.tick(a):
                break
    out = ep.metrics
    out["steps"] = ep.steps
    if record_frames:
        out["frames"] = ep.frames
    return out


@dataclass
class LoopResult:
    metrics: dict
    ticks: int
    overruns: int
    tick_s: list[float] = field(default_factory=list)  # wall time from one tick start to the next
    act_s: list[float] = field(default_factory=list)  # time inside chunker.act
    sources: list[str] = field(default_factory=list)  # "chunk" | "ensemble" | "hold" per tick
    chunker: dict = field(default_factory=dict)
    latency: dict = field(default_factory=dict)
    frames: list = field(default_factory=list)


def run_wall_episode(
    env: UR5Env,
    chunker: ActionChunker,
    seed: int | None = None,
    *,
    record_frames: bool = False,
    on_tick: Callable[[int, Episode, ActionChunker], None] | None = None,
    latency: LatencyStats | None = None,
    policy_stats: LatencyStats | None = None,
) -> LoopResult:
    """One wall-clock-paced episode (see the module docstring). ``on_tick(k, episode, chunker)`` runs after
    each tick's step (tests use it to stop/start the server mid-episode). ``policy_stats`` is the client's
    LatencyStats: the timings recorded during this episode are copied into ``latency``."""
    ep = Episode(env, seed=seed, n_obs_steps=1, record_frames=record_frames)
    chunker.reset()
    n_before = policy_stats.count if policy_stats is not None else 0
    chunker.warmup(ep.obs)  # the robot does not start moving before a first chunk
    period = chunker.period_s
    res = LoopResult(metrics={}, ticks=0, overruns=0)
    start = time.perf_counter()
    next_deadline = start
    last_tick = None
    k = 0
    while not ep.done:
        t_tick = time.perf_counter()
        if last_tick is not None:
            res.tick_s.append(t_tick - last_tick)
        last_tick = t_tick
        action = chunker.act(ep.obs)
        res.act_s.append(chunker.last_step.act_s)
        res.sources.append(chunker.last_step.source)
        ep.tick(action)
        if on_tick is not None:
            on_tick(k, ep, chunker)
        k += 1
        next_deadline += period
        now = time.perf_counter()
        if now > next_deadline:
            res.overruns += 1
            next_deadline = now
        else:
            time.sleep(next_deadline - now)
    res.ticks = k
    res.metrics = ep.metrics
    res.chunker = chunker.stats()
    res.frames = ep.frames
    if policy_stats is not None:
        new = policy_stats.timings()[-(policy_stats.count - n_before) :] if policy_stats.count > n_before else []
        ep_stats = LatencyStats(max(len(new), 1))
        for t in new:
            ep_stats.record(t)
            if latency is not None:
                latency.record(t)
        res.latency = ep_stats.summary()
    return res


class ExpertPolicy:
    """A task's scripted expert behind the chunk-policy interface. It is a feedback controller, so its chunk
    holds one action, at the newest observation's row (``n_obs_steps - 1``, the rows before are never run):
    run it with n_action_steps=1. It reads the latest observation of the stack."""

    def __init__(self, env: UR5Env, seed: int | None = None):
        self.env = env
        self.seed = seed
        self.expert = env.make_expert(seed)

    def reset(self) -> None:
        self.expert = self.env.make_expert(self.seed)

    def predict(self, obs: dict) -> np.ndarray:
        n_obs_steps = len(next(iter(obs.values())))
        latest = {k: np.asarray(v)[-1] for k, v in obs.items()}
        action = np.asarray(self.expert.act(latest), dtype=np.float32)
        return np.repeat(action[None], n_obs_steps, axis=0)


class TickDelayedPolicy:
    """A policy whose answers come ``delay_ticks`` control ticks late, in the loop's ticks (see
    :func:`run_delayed_episode`, which advances them). Calls made before :meth:`start` are not delayed."""

    def __init__(self, policy, delay_ticks: int):
        if delay_ticks < 0:
            raise ValueError(f"delay_ticks must be >= 0, got {delay_ticks}")
        self.policy, self.delay_ticks = policy, int(delay_ticks)
        self._cv = threading.Condition()
        self.tick = 0
        self.entered = 0  # delayed calls that have started
        self.pending_since: int | None = None  # tick the call in progress was sent in
        self._started = False
        self._episode = 0  # a call from an earlier episode is released, never held into the next one

    @property
    def last_response(self) -> dict | None:
        return getattr(self.policy, "last_response", None)

    def start(self) -> None:
        with self._cv:
            self._started, self.tick, self.entered, self.pending_since = True, 0, 0, None
            self._episode += 1

    def predict(self, obs: dict[str, np.ndarray], **kw: Any) -> np.ndarray:
        with self._cv:
            if not self._started:
                return self.policy.predict(obs, **kw)
            sent, episode = self.tick, self._episode
            self.entered += 1
            self.pending_since = sent
            self._cv.notify_all()
        try:
            out = self.policy.predict(obs, **kw)
        finally:
            with self._cv:
                while self.tick < sent + 1 + self.delay_ticks and self._started and self._episode == episode:
                    self._cv.wait(0.5)
                if self._episode == episode:
                    self.pending_since = None
        return out

    def advance(self) -> None:
        with self._cv:
            self.tick += 1
            self._cv.notify_all()

    def due(self) -> bool:
        """True when the call in progress must be answered before the next tick."""
        with self._cv:
            return self.pending_since is not None and self.tick >= self.pending_since + 1 + self.delay_ticks

    def wait_entered(self, n: int, timeout_s: float = 30.0) -> None:
        with self._cv:
            if not self._cv.wait_for(lambda: self.entered >= n, timeout_s):
                raise TimeoutError(f"the chunker's request {n} did not reach the policy within {timeout_s} s")

    def stop(self) -> None:
        with self._cv:
            self._started = False
            self._cv.notify_all()


def run_delayed_episode(
    env: UR5Env, chunker: ActionChunker, delayed: TickDelayedPolicy, seed: int | None = None, timeout_s: float = 30.0
) -> dict:
    """One episode of ``chunker`` (an ``ActionChunker`` around ``delayed``, with ``max_wait_s=0``) whose
    answers arrive ``delayed.delay_ticks`` ticks late; returns the episode metrics plus the chunker's stats."""
    ep = Episode(env, seed=seed, n_obs_steps=1)
    chunker.reset()
    delayed.stop()
    chunker.warmup(ep.obs)  # the robot does not start moving before a first chunk
    requests_before = chunker.requests_sent
    delayed.start()
    try:
        while not ep.done:
            action = chunker.act(ep.obs)
            sent = chunker.requests_sent - requests_before
            delayed.wait_entered(sent, timeout_s)  # its send tick is recorded before time moves on
            ep.tick(action)
            delayed.advance()
            if delayed.due() and not chunker.wait_answer(timeout_s):
                raise TimeoutError(f"no answer within {timeout_s} s")
    finally:
        delayed.stop()
    out = ep.metrics
    out["steps"] = ep.steps
    out["chunker"] = chunker.stats()
    return out
