"""The chunk-row rule (client.protocol.executed_rows, DESIGN.md §4) against an oracle: a chunk policy that answers
with the expert's own future, recorded from one expert episode. Replaying the recorded actions reproduces that
episode exactly, so any loop that executes a row other than the newest observation's (``n_obs_steps - 1``,
shifted by the ticks since the observation) drives the arm off the recorded path and the oracle, which finds its
place by the observation it is given, raises."""

from __future__ import annotations

import numpy as np
import pytest

import sim_robot
from client import ActionChunker
from client.protocol import executed_rows
from sim_robot.rollout import Episode, run_episode

SEED, HORIZON, N_OBS, N_ACT = 1000, 16, 2, 8


class OracleChunkPolicy:
    """Answers the observation of tick k with ``actions[k - (n_obs_steps - 1) + r]`` at row r (the expert's
    future, padded with its last action). Raises when the observation is not on the recorded path."""

    def __init__(self, obs_path: list[dict], actions: np.ndarray, horizon: int, n_obs_steps: int):
        self.obs_path, self.actions, self.horizon, self.n_obs_steps = obs_path, actions, horizon, n_obs_steps

    def _tick_of(self, newest: dict) -> int:
        for k, o in enumerate(self.obs_path):
            if all(np.array_equal(o[key], newest[key]) for key in o):
                return k
        raise AssertionError("the loop left the expert's path: it executed a row the rule does not name")

    def predict(self, obs: dict, **_) -> np.ndarray:
        k = self._tick_of({key: np.asarray(v)[-1] for key, v in obs.items()})
        rows = np.arange(self.horizon) + k - (self.n_obs_steps - 1)
        return self.actions[np.clip(rows, 0, len(self.actions) - 1)]


class ActionLog:
    """Wraps an env: records every commanded action."""

    def __init__(self, env):
        self.env, self.actions = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action):
        self.actions.append(np.asarray(action, dtype=np.float64).copy())
        return self.env.step(action)


@pytest.fixture(scope="module")
def expert_episode():
    env = sim_robot.make("candy_push")
    ep = Episode(env, seed=SEED, n_obs_steps=1)
    expert = env.make_expert(SEED)
    obs_path, actions = [ep.obs], []
    while not ep.done:
        actions.append(np.asarray(expert.act(ep.obs), dtype=np.float64))
        ep.tick(actions[-1])
        obs_path.append(ep.obs)
    assert ep.metrics["success"], "the expert should succeed on the oracle's seed"
    return obs_path, np.stack(actions), ep.metrics


def test_executed_rows_start_at_the_newest_observations_row():
    chunk = np.arange(16 * 2).reshape(16, 2)
    np.testing.assert_array_equal(executed_rows(chunk, 2, 8), chunk[1:9])
    np.testing.assert_array_equal(executed_rows(chunk, 1, 8), chunk[0:8])
    with pytest.raises(ValueError, match=r"cannot hold rows 1\.\.16"):
        executed_rows(chunk, 2, 16)


def test_sync_loop_executes_the_oracles_rows_and_reproduces_the_expert(expert_episode):
    obs_path, actions, metrics = expert_episode
    env = ActionLog(sim_robot.make("candy_push"))
    out = run_episode(
        env, OracleChunkPolicy(obs_path, actions, HORIZON, N_OBS), seed=SEED, n_obs_steps=N_OBS, n_action_steps=N_ACT
    )
    np.testing.assert_array_equal(np.stack(env.actions), actions)
    assert out["success"] and out["time_to_complete"] == metrics["time_to_complete"]


def test_chunker_executes_the_oracles_rows_and_reproduces_the_expert(expert_episode):
    obs_path, actions, metrics = expert_episode
    env = sim_robot.make("candy_push")
    ch = ActionChunker(OracleChunkPolicy(obs_path, actions, HORIZON, N_OBS), N_ACT, env.control_hz, n_obs_steps=N_OBS)
    ep = Episode(env, seed=SEED, n_obs_steps=1)
    executed, sources = [], []
    try:
        ch.warmup(ep.obs)
        while not ep.done:
            executed.append(ch.act(ep.obs))
            sources.append(ch.last_step.source)
            ep.tick(executed[-1])
            assert ch.wait_answer(5) or not ch.in_flight  # no latency: every answer is in before the next tick
    finally:
        ch.close()
    assert set(sources) == {"chunk"}
    np.testing.assert_array_equal(np.stack(executed), actions)
    assert ep.metrics["success"] and ep.metrics["time_to_complete"] == metrics["time_to_complete"]
