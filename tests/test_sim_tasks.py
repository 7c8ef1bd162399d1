"""The four UR5 tasks: API, determinism, the robot loop, and the scripted experts' success rate."""

from __future__ import annotations

import numpy as np
import pytest

import sim_robot
from sim_robot.rollout import Episode, ExpertPolicy, run_episode

TASKS = ["painting", "candy_push", "peg_in_hole", "candy_push_dynamic"]
EXPECTED_KEYS = {
    "painting": {"ee_pos": 3, "tool": 2, "target": 4},
    "candy_push": {"ee_pos": 3, "candies": 6},
    "candy_push_dynamic": {"ee_pos": 3, "candies": 6, "ball": 2},
    "peg_in_hole": {"ee_pos": 3, "hole_est": 2, "ft": 6},
}
ACTION_DIM = {"painting": 3, "candy_push": 2, "candy_push_dynamic": 2, "peg_in_hole": 3}


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    e = sim_robot.make(request.param)
    yield e
    e.close()


def test_make_rejects_unknown_task():
    with pytest.raises(ValueError, match="unknown task 'sorting'"):
        sim_robot.make("sorting")
    assert set(sim_robot.TASKS) == {*TASKS, "pusht", "dynamic_pusht"}  # Push-T: tests/test_pusht.py


def test_spec_and_observations_agree(env):
    spec = env.obs_spec
    assert {k: v["shape"] for k, v in spec.items()} == {k: [n] for k, n in EXPECTED_KEYS[env.name].items()}
    assert env.action_dim == ACTION_DIM[env.name] and env.control_hz == 10.0
    obs, info = env.reset(seed=3)
    assert info == {"success": False, "time": 0.0}
    assert set(obs) == set(spec)
    for k, s in spec.items():
        assert obs[k].shape == tuple(s["shape"]) and obs[k].dtype == np.dtype(s["dtype"])
    assert env.action_low.shape == env.action_high.shape == (env.action_dim,)


def test_bad_actions_are_refused_with_a_clear_error(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"action must have shape \({env.action_dim},\)"):
        env.step(np.zeros(env.action_dim + 1))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.full(env.action_dim, np.nan))


def test_step_before_reset_is_an_error():
    e = sim_robot.make("candy_push")
    with pytest.raises(RuntimeError, match="call reset"):
        e.step(np.zeros(2))


def test_episodes_are_deterministic_for_a_seed(env):
    def trace(seed):
        expert = env.make_expert(seed)
        obs, _ = env.reset(seed=seed)
        out = []
        for _ in range(30):
            obs, r, term, trunc, _ = env.step(expert.act(obs))
            out.append(np.concatenate([obs[k].ravel() for k in sorted(obs)]))
            if term or trunc:
                break
        return np.array(out)

    a, b, c = trace(11), trace(11), trace(12)
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)


@pytest.mark.slow  # an episode to its time limit per task
def test_time_limit_truncates_with_metrics(env):
    obs, _ = env.reset(seed=0)
    hold = obs["ee_pos"][: env.action_dim] if env.action_dim == 2 else obs["ee_pos"]
    steps = 0
    while True:
        obs, r, term, trunc, info = env.step(hold)
        steps += 1
        if term or trunc:
            break
    assert trunc and not term
    assert steps == round(env.time_limit * env.control_hz)
    m = info["metrics"]
    assert m["success"] is False and np.isnan(m["time_to_complete"])
    assert m["episode_time"] == pytest.approx(env.time_limit)
    assert m["avg_jerk"] < 1.0  # the arm held still
    assert len(env.ee_log) == round(env.time_limit * 100) + 1  # 100 Hz record


class ChunkRecorder:
    """A chunk policy that replays the expert's action for `horizon` steps and records what it was given."""

    def __init__(self, env, horizon=4):
        self.expert, self.horizon, self.calls = env.make_expert(0), horizon, []

    def predict(self, obs):
        self.calls.append({k: v.copy() for k, v in obs.items()})
        a = self.expert.act({k: v[-1] for k, v in obs.items()})
        return np.repeat(np.asarray(a, np.float32)[None], self.horizon, axis=0)


def test_run_episode_executes_n_action_steps_per_chunk_and_pads_history():
    env = sim_robot.make("candy_push", time_limit=3.0)
    pol = ChunkRecorder(env, horizon=4)
    m = run_episode(env, pol, seed=0, n_obs_steps=2, n_action_steps=3)
    assert m["steps"] == 30 and m["episode_time"] == pytest.approx(3.0)
    assert len(pol.calls) == 10  # ceil(30 / 3)
    first = pol.calls[0]
    assert first["ee_pos"].shape == (2, 3) and first["candies"].shape == (2, 6)
    np.testing.assert_array_equal(first["ee_pos"][0], first["ee_pos"][1])  # padded by repetition
    assert not np.array_equal(pol.calls[1]["ee_pos"][0], pol.calls[1]["ee_pos"][1])
    with pytest.raises(ValueError, match=r"must return \(horizon, 2\)"):
        run_episode(env, type("P", (), {"predict": lambda self, o: np.zeros((4, 3))})(), seed=0)


def test_episode_tick_api_matches_run_episode():
    env = sim_robot.make("peg_in_hole")
    m_loop = run_episode(env, ExpertPolicy(env, seed=5), seed=5, n_action_steps=1)
    ep = Episode(env, seed=5, n_obs_steps=1)
    expert = env.make_expert(5)
    while not ep.done:
        ep.tick(expert.act(ep.obs))
    assert ep.metrics["time_to_complete"] == m_loop["time_to_complete"]
    assert ep.metrics["avg_jerk"] == pytest.approx(m_loop["avg_jerk"])
    with pytest.raises(RuntimeError, match="ended"):
        ep.tick(np.zeros(3))


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_in_at_least_90_percent_of_10_seeded_episodes(task):
    """10 seeds: the collection reports each expert's rate over 100+ episodes (docs/training.md); this guards a
    regression that costs the expert more than one episode in ten."""
    env = sim_robot.make(task)
    seeds = range(100, 110)
    results = [run_episode(env, ExpertPolicy(env, seed=s), seed=s, n_action_steps=1) for s in seeds]
    rate = np.mean([r["success"] for r in results])
    assert rate >= 0.9, [(s, r["success"]) for s, r in zip(seeds, results)]
    done = [r for r in results if r["success"]]
    assert all(0 < r["time_to_complete"] <= env.time_limit for r in done)
    assert all(np.isfinite(r["avg_jerk"]) and r["avg_jerk"] > 0 for r in results)
    if task == "painting":
        assert np.mean([r["iou"] for r in results]) > 70.0
