"""Push-T and Dynamic Push-T on gym-pusht: the task API, the coverage metric, the ball, and the scripted expert."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim_robot
from sim_robot.collect import expert_episode
from sim_robot.pusht_space import AGENT_RADIUS, BALL_RADIUS, BALL_SPEED

GOAL = (256.0, 256.0, math.pi / 4)


def orange_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(((r > 200) & (g > 90) & (g < 200) & (b < 80)).sum())


@pytest.mark.parametrize("task", ["pusht", "dynamic_pusht"])
@pytest.mark.parametrize("images", [False, True])
def test_spec_and_observations_agree(task, images):
    env = sim_robot.make(task, images=images)
    obs, info = env.reset(seed=1000)
    assert info == {"success": False, "time": 0.0}
    spec = env.obs_spec
    assert set(obs) == set(spec)
    for k, s in spec.items():
        assert obs[k].shape == tuple(s["shape"]) and obs[k].dtype == np.dtype(s["dtype"]), k
    expected = {"agent_pos", "pixels"} if images else {"agent_pos", "environment_state"}
    if task == "dynamic_pusht" and not images:
        expected.add("ball")
    assert set(spec) == expected
    assert env.action_dim == 2 and env.control_hz == 10.0
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 1.0]))
    env.close()


def test_an_episode_runs_300_steps_with_the_agent_logged_at_100_hz():
    env = sim_robot.make("pusht")
    env.reset(seed=1001)
    done, steps = False, 0
    while not done:
        _, _, term, trunc, info = env.step(np.array([20.0, 20.0]))  # the far corner: the T is never pushed
        steps += 1
        done = term or trunc
    assert steps == 300 and not term
    m = info["metrics"]
    assert m["success"] is False and math.isnan(m["time_to_complete"]) and m["episode_time"] == 30.0
    assert 0.0 <= m["coverage"] < 1.0
    assert len(env.ee_log) == 1 + 10 * steps


def test_the_coverage_score_is_the_best_reward_and_success_ends_the_episode():
    env = sim_robot.make("pusht")
    env.reset(seed=1002)
    block = env.env.block
    block.angle = GOAL[2]
    block.position = GOAL[:2]
    env.env.agent.position = (40.0, 40.0)
    _, reward, term, trunc, info = env.step(np.array([40.0, 40.0]))
    assert term and not trunc and reward == 1.0 and info["coverage"] > 0.95
    m = info["metrics"]
    assert m["success"] is True and m["coverage"] == 1.0 and m["time_to_complete"] == pytest.approx(0.1)


def test_off_goal_the_score_is_the_coverage_over_0_95():
    env = sim_robot.make("pusht")
    env.reset(seed=1003)
    block = env.env.block
    block.angle = GOAL[2]
    block.position = (GOAL[0] + 20.0, GOAL[1])
    _, reward, term, _, info = env.step(np.array([40.0, 40.0]))
    assert not term and 0.3 < info["coverage"] < 0.95
    assert reward == pytest.approx(info["coverage"] / 0.95)


def ball_run(seed: int, steps: int, agent=(30.0, 480.0)):
    env = sim_robot.make("dynamic_pusht", time_limit=steps / 10.0 + 10.0)
    env.reset(seed=seed)
    env.env.block.position = (-500.0, -500.0)  # out of the ball's way: it meets only walls and the agent
    env.env.agent.position = agent
    track = []
    for _ in range(steps):
        env.step(np.array(agent))
        track.append((tuple(env.ball.position), tuple(env.ball.velocity)))
    return env, track


def test_the_ball_keeps_100_units_a_second_and_bounces_off_every_wall():
    _, track = ball_run(seed=1004, steps=600)
    speeds = [math.hypot(*v) for _, v in track]
    assert max(abs(s - BALL_SPEED) for s in speeds) < 1e-6
    hit = set()
    for (p0, v0), (_, v1) in zip(track[:-1], track[1:]):
        if v0[0] * v1[0] < 0:
            hit.add("left" if p0[0] < 256 else "right")
        if v0[1] * v1[1] < 0:
            hit.add("bottom" if p0[1] < 256 else "top")
    assert hit == {"left", "right", "bottom", "top"}
    # between bounces it moves 10 units a 10 Hz step, in a straight line
    straight = [(a, b) for (a, va), (b, vb), (_, vc) in zip(track, track[1:], track[2:]) if va == vb == vc]
    assert len(straight) > 300
    # (to within pymunk's contact slop, which can nudge a ball that grazes a wall without turning it)
    assert all(math.dist(a, b) == pytest.approx(BALL_SPEED / 10, abs=0.01) for a, b in straight)


def test_the_ball_bounces_off_the_agent():
    env, _ = ball_run(seed=1005, steps=1)
    ball = env.ball
    ahead = np.array(ball.position) + np.array(ball.velocity) / BALL_SPEED * (AGENT_RADIUS + BALL_RADIUS + 12.0)
    env.env.agent.position = tuple(ahead)
    v_before = np.array(ball.velocity)
    for _ in range(3):
        env.step(ahead)
    assert float(np.dot(v_before, np.array(ball.velocity))) < 0  # sent back
    assert np.linalg.norm(np.array(ball.position) - ahead) >= AGENT_RADIUS + BALL_RADIUS - 1.0
    assert math.hypot(*ball.velocity) == pytest.approx(BALL_SPEED)


def test_two_seeds_give_two_ball_trajectories_and_one_seed_one():
    _, a = ball_run(seed=1006, steps=20)
    _, b = ball_run(seed=1007, steps=20)
    _, c = ball_run(seed=1006, steps=20)
    assert a == c and a != b


def test_the_image_shows_the_ball():
    dyn = sim_robot.make("dynamic_pusht", images=True)
    obs, _ = dyn.reset(seed=1008)
    plain = sim_robot.make("pusht", images=True)
    plain_obs, _ = plain.reset(seed=1008)
    assert orange_pixels(obs["pixels"]) > 10 and orange_pixels(plain_obs["pixels"]) == 0
    assert orange_pixels(dyn.render()) > 50


@pytest.mark.slow
@pytest.mark.parametrize("task", ["pusht", "dynamic_pusht"])
def test_the_expert_pushes_the_t_home(task):
    env = sim_robot.make(task)
    scores, actions = [], []
    for seed in range(1010, 1014):
        _, acts, m = expert_episode(env, seed)
        scores.append(m["coverage"])
        actions.append(np.array(acts))
    assert np.mean(scores) >= 0.9, scores
    steps = np.concatenate([np.linalg.norm(np.diff(a, axis=0), axis=1) for a in actions])
    assert steps.max() < 40.0  # target points a hand could give at 10 Hz, no jumps


@pytest.mark.slow
def test_a_pusht_policy_is_served_scored_and_recorded_in_the_ledger(tmp_path, monkeypatch):
    """Collect, train a tiny policy, export it, and score it through the server: the episodes CSV has the coverage
    score, the ledger has the scoring, and a second scoring on the final seeds is refused without a reason."""
    import csv

    from sim_robot import ledger
    from tests.conftest import TINY_TRAIN_ARGS, run_cli

    book = tmp_path / "ledger.csv"
    monkeypatch.setenv(ledger.LEDGER_ENV, str(book))
    data, run, bundle = tmp_path / "pusht.zarr", tmp_path / "run", tmp_path / "models" / "pusht_tiny" / "1"
    run_cli("sim_robot.collect", "--task", "pusht", "--episodes", "2", "--out", str(data), "--seed", "0")
    run_cli("training.train", "--data", str(data), "--out", str(run), "--algo", "dp", "--epochs", "1", *TINY_TRAIN_ARGS)
    run_cli("training.export", str(run), "--out", str(bundle))
    episodes = tmp_path / "episodes.csv"
    args = ["--task", "pusht", "--seed", "2050", "--episodes", "1", "--label", "tiny", "--episodes-csv", str(episodes)]
    run_cli("sim_robot.score", str(bundle), *args)
    (row,) = list(csv.DictReader(open(episodes)))
    assert row["label"] == "tiny" and 0.0 <= float(row["coverage"]) <= 1.0 and row["success"] in ("True", "False")
    (scored,) = ledger.read_ledger(book)
    assert (scored["seed_set"], scored["seeds"], scored["task"], scored["label"]) == (
        "final",
        "2050-2050",
        "pusht",
        "tiny",
    )
    from sim_robot.score import main as score

    assert score([str(bundle), *args]) == 2  # refused: the first scoring counts
    assert score([str(bundle), *args, "--rescore", "same label"]) == 2  # refused: it would replace the first's rows
    again = [*args[:-3], "tiny_again", *args[-2:]]
    run_cli("sim_robot.score", str(bundle), *again, "--rescore", "checking the refusal")
    assert [r["rescore"] for r in ledger.read_ledger(book)] == ["", "checking the refusal"]
    assert {r["label"] for r in csv.DictReader(open(episodes))} == {"tiny", "tiny_again"}
