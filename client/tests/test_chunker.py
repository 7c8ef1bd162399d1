"""ActionChunker unit tests against in-process policy objects (no server: these exercise the chunker's
bookkeeping, threading and hold logic; the real server is exercised in tests/test_e2e*.py).

The policies here answer an observation whose scalar ``t`` is the tick it was taken at with actions whose
value is the tick each row is meant for, so "the action executed at tick t has value t" is exactly
"no stale action was executed".
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from client import ActionChunker, PolicyUnavailable

HORIZON = 10


class TickPolicy:
    """actions[j] = t_obs + j - offset (so row offset + i is for tick t_obs + i); optional gate or delay."""

    def __init__(self, offset: int = 0, delay_s: float = 0.0, gated: bool = False, value_shift: float = 0.0):
        self.offset = offset
        self.delay_s = delay_s
        self.gated = gated
        self.value_shift = value_shift
        self.calls: list[dict] = []
        self.release = threading.Semaphore(0)
        self.fail: Exception | None = None
        self.bad: np.ndarray | None = None

    def predict(self, obs):
        self.calls.append({k: v.copy() for k, v in obs.items()})
        if self.gated:
            assert self.release.acquire(timeout=10), "test never released the gated policy"
        if self.delay_s:
            time.sleep(self.delay_s)
        if self.fail is not None:
            raise self.fail
        if self.bad is not None:
            return self.bad
        t = float(obs["t"][-1, 0])
        rows = t + np.arange(HORIZON, dtype=np.float64) - self.offset + self.value_shift
        return np.stack([rows, -rows], axis=1).astype(np.float32)


def calls(pol: TickPolicy, n: int) -> list[dict]:
    """The policy's calls once it has received n (the worker thread calls it asynchronously)."""
    deadline = time.monotonic() + 5
    while len(pol.calls) < n and time.monotonic() < deadline:
        time.sleep(0.001)
    return pol.calls


def obs_at(t: int) -> dict:
    return {"t": np.array([t], np.float32), "img": np.full((2, 2, 3), t % 256, np.uint8)}


def test_aligns_by_elapsed_ticks_and_drops_stale_actions():
    pol = TickPolicy(gated=True)
    ch = ActionChunker(
        pol, n_action_steps=6, control_hz=100, prefetch_ticks=2, max_wait_s=0, hold_action=np.array([-1.0, 1.0])
    )
    a0 = ch.act(obs_at(0))  # request for obs of tick 0 goes out, nothing to execute yet
    assert ch.last_step.source == "hold" and np.array_equal(a0, [-1.0, 1.0]) and ch.holding
    ch.act(obs_at(1))
    ch.act(obs_at(2))
    pol.release.release()
    assert ch.wait_answer(5)
    a3 = ch.act(obs_at(3))  # the chunk of tick 0 arrives at tick 3: rows 0..2 are stale
    assert ch.last_step.source == "chunk" and ch.last_step.obs_tick == 0 and ch.last_step.index == 3
    assert a3[0] == 3.0 and not ch.holding
    s = ch.stats()
    assert s["actions_dropped_stale"] == 3 and s["hold_ticks"] == 3 and s["chunk_ticks"] == 1 and s["holds"] == 1
    # the chunk (ticks 0..5) has 3 left at tick 3 -> 2 left at tick 4: the prefetch went out at tick 4
    ch.act(obs_at(4))
    assert ch.stats()["requests"] == 2 and calls(pol, 2)[1]["t"][-1, 0] == 4
    ch.act(obs_at(5))
    a6 = ch.act(obs_at(6))  # chunk of tick 0 ran out, prefetch not answered: hold
    assert ch.last_step.source == "hold" and a6[0] == 5.0
    pol.release.release()
    assert ch.wait_answer(5)
    for t in range(7, 9):
        a = ch.act(obs_at(t))
        assert ch.last_step.obs_tick == 4 and a[0] == t
    ch.close()


def test_chunk_older_than_its_window_is_dropped_whole_and_refetched():
    pol = TickPolicy(gated=True)
    ch = ActionChunker(pol, n_action_steps=4, control_hz=100, prefetch_ticks=1, max_wait_s=0, hold_action=np.zeros(2))
    for t in range(5):
        ch.act(obs_at(t))
    pol.release.release()
    assert ch.wait_answer(5)
    ch.act(obs_at(5))  # answer for tick 0 covers 0..3: entirely stale at tick 5
    s = ch.stats()
    assert s["chunks_stale"] == 1 and s["actions_dropped_stale"] == 4 and ch.last_step.source == "hold"
    assert ch.stats()["requests"] == 2 and calls(pol, 2)[1]["t"][-1, 0] == 5  # a new request, tick 5's obs
    pol.release.release()
    assert ch.wait_answer(5)
    a = ch.act(obs_at(6))
    assert ch.last_step.source == "chunk" and a[0] == 6.0
    ch.close()


def test_waits_within_the_tick_for_an_in_flight_answer():
    pol = TickPolicy()  # answers at once
    ch = ActionChunker(pol, n_action_steps=4, control_hz=5, prefetch_ticks=0, max_wait_s=0.15)
    a = ch.act(obs_at(0))  # no chunk yet, but the answer comes within max_wait_s
    assert ch.last_step.source == "chunk" and ch.last_step.index == 0 and a[0] == 0.0
    assert ch.last_step.waited_s <= 0.15 + 0.1
    ch.close()


def test_prefetch_off_requests_only_when_the_chunk_ran_out():
    pol = TickPolicy(gated=True)
    ch = ActionChunker(pol, n_action_steps=3, control_hz=100, prefetch_ticks=0, max_wait_s=0, hold_action=np.zeros(2))
    ch.act(obs_at(0))
    pol.release.release()
    assert ch.wait_answer(5)
    for t in range(1, 3):
        ch.act(obs_at(t))
        assert ch.stats()["requests"] == 1
    ch.act(obs_at(3))  # chunk of tick 0 covered 0..2
    assert ch.stats()["requests"] == 2 and ch.last_step.source == "hold"
    pol.release.release()
    ch.close()


def test_action_offset_defaults_to_dp_convention_and_obs_history_is_stacked():
    pol = TickPolicy(offset=1, gated=True)  # row 1 (n_obs_steps - 1) is the newest observation's action
    ch = ActionChunker(
        pol, n_action_steps=4, control_hz=100, n_obs_steps=2, prefetch_ticks=1, max_wait_s=0, hold_action=np.zeros(2)
    )
    ch.act(obs_at(0))
    first = calls(pol, 1)[0]
    assert first["t"].shape == (2, 1) and first["img"].shape == (2, 2, 2, 3)
    assert np.array_equal(first["t"][:, 0], [0, 0])  # padded by repeating the first observation
    pol.release.release()
    assert ch.wait_answer(5)
    for t in range(1, 4):
        assert ch.act(obs_at(t))[0] == t
    assert np.array_equal(calls(pol, 2)[1]["t"][:, 0], [2, 3])  # prefetch at tick 3 carries ticks 2 and 3
    pol.release.release()
    ch.close()


def test_temporal_ensembling_blends_overlapping_chunks_with_act_weights():
    m = 0.5
    pol = TickPolicy(gated=True)
    ch = ActionChunker(pol, n_action_steps=6, control_hz=100, prefetch_ticks=3, ensemble_m=m, max_wait_s=0)
    assert ch.act(obs_at(0)) is None and ch.last_step.source == "none"  # nothing ever commanded, no hold target
    pol.release.release()
    assert ch.wait_answer(5)
    for t in range(1, 4):
        ch.act(obs_at(t))  # tick 3: 3 left -> prefetch with obs of tick 3
    pol.value_shift = 100.0  # the second chunk disagrees by +100
    pol.release.release()
    assert ch.wait_answer(5)
    a = ch.act(obs_at(4))
    w_old, w_new = 1.0, np.exp(-m)
    want = (w_old * 4 + w_new * 104) / (w_old + w_new)
    assert ch.last_step.source == "ensemble" and ch.last_step.n_chunks == 2
    assert a[0] == pytest.approx(want, rel=1e-12)
    ch.act(obs_at(5))
    a6 = ch.act(obs_at(6))  # the first chunk (ticks 0..5) expired
    assert ch.last_step.source == "chunk" and a6[0] == 106.0
    ch.close()


def test_holds_on_errors_reports_and_resumes():
    pol = TickPolicy()
    ch = ActionChunker(
        pol, n_action_steps=3, control_hz=100, prefetch_ticks=1, max_wait_s=0.005, retry_backoff_s=(0.001, 0.002)
    )
    for t in range(2):
        ch.act(obs_at(t))
        ch.wait_answer(5)
    pol.fail = PolicyUnavailable("server down", code="unreachable")
    held = []
    t = 2
    while len(held) < 5 and t < 500:
        a = ch.act(obs_at(t))
        ch.wait_answer(5)
        if ch.last_step.source == "hold":
            held.append(a)
        t += 1
    assert len(held) == 5 and all(np.array_equal(h, held[0]) for h in held)  # the last commanded target
    assert ch.holding and isinstance(ch.last_error, PolicyUnavailable) and ch.stats()["errors"] >= 1
    pol.fail = None
    for _ in range(400):  # bounded: backoff is at most 2 ms
        t += 1
        a = ch.act(obs_at(t))
        ch.wait_answer(5)
        if ch.last_step.source == "chunk":
            break
    assert ch.last_step.source == "chunk" and a[0] == t and not ch.holding and ch.last_error is None
    ch.close()


def test_refuses_non_finite_or_misshapen_actions():
    pol = TickPolicy()
    ch = ActionChunker(pol, n_action_steps=3, control_hz=100, max_wait_s=0.005, hold_action=np.ones(2))
    pol.bad = np.full((HORIZON, 2), np.nan, np.float32)
    ch.act(obs_at(0))
    ch.wait_answer(5)
    ch.act(obs_at(1))
    assert ch.last_step.source == "hold" and "non-finite" in str(ch.last_error)
    pol.bad = np.zeros(5, np.float32)
    ch.reset()
    ch.act(obs_at(0))
    ch.wait_answer(5)
    ch.act(obs_at(1))
    assert ch.last_step.source == "hold" and "shape" in str(ch.last_error)
    ch.close()


def test_reset_discards_the_answer_of_the_previous_episode():
    pol = TickPolicy(gated=True)
    ch = ActionChunker(pol, n_action_steps=4, control_hz=100, max_wait_s=0, hold_action=np.zeros(2))
    for t in range(3):
        ch.act(obs_at(t + 50))
    ch.reset()
    pol.release.release()  # the old episode's answer (obs value 50) comes back now
    time.sleep(0.05)
    ch.act(obs_at(0))  # new episode: a fresh request; the old answer is not used
    assert ch.last_step.source == "hold" and ch.tick == 1
    pol.release.release()
    assert ch.wait_answer(5)
    assert ch.act(obs_at(1))[0] == 1.0
    ch.close()


def test_warmup_blocks_for_the_first_chunk():
    pol = TickPolicy()
    ch = ActionChunker(pol, n_action_steps=4, control_hz=100, prefetch_ticks=1, max_wait_s=0)
    ch.warmup(obs_at(0))
    assert ch.act(obs_at(0))[0] == 0.0 and ch.last_step.source == "chunk"
    with pytest.raises(RuntimeError, match="before the first act"):
        ch.warmup(obs_at(1))
    ch.close()


def test_wall_clock_loop_keeps_its_period_with_a_slow_policy():
    """A policy slower than a tick (2.5 ticks) but faster than a chunk (8 ticks), paced at 20 Hz."""
    hz, n = 20.0, 8
    period = 1 / hz
    pol = TickPolicy(delay_s=2.5 * period)
    ch = ActionChunker(pol, n_action_steps=n, control_hz=hz, prefetch_ticks=4, hold_action=np.zeros(2))
    ticks = 40
    start = time.perf_counter()
    served = 0
    for t in range(ticks):
        a = ch.act(obs_at(t))
        if ch.last_step.source == "chunk":
            served += 1
            assert a[0] == t, f"tick {t} executed an action meant for tick {a[0]}"
        time.sleep(max(0.0, start + (t + 1) * period - time.perf_counter()))
    s = ch.stats()
    assert s["max_act_s"] < 1.5 * period  # structural: act() never blocked the loop beyond a tick
    assert served > 0 and s["chunks_received"] >= 2 and s["arrival_age_ticks_max"] >= 1
    ch.close()


@pytest.mark.parametrize(
    "kw,msg",
    [
        (dict(n_action_steps=0), "n_action_steps"),
        (dict(control_hz=0), "control_hz"),
        (dict(prefetch_ticks=8), "prefetch_ticks"),
        (dict(max_wait_s=0.2), "max_wait_s"),
        (dict(ensemble_m=-1.0), "ensemble_m"),
        (dict(n_obs_steps=0), "n_obs_steps"),
    ],
)
def test_bad_arguments_are_named(kw, msg):
    args = dict(n_action_steps=8, control_hz=10)
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        ActionChunker(TickPolicy(), **args)
    with pytest.raises(TypeError, match="predict"):
        ActionChunker(object(), 8, 10)
