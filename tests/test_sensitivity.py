"""The measure behind bench.sensitivity (devkit/sensitivity.py): the expert's Jacobian on a real push state, and
the summary that tells a policy that follows the expert from one that copies its own position."""

from __future__ import annotations

import copy

import numpy as np

import sim_robot
from devkit import sensitivity
from sim_robot.rollout import Episode


def test_the_pushing_expert_follows_its_candy_and_not_its_own_position():
    env = sim_robot.make("candy_push")
    expert = env.make_expert(2000)
    ep = Episode(env, seed=2000, n_obs_steps=1)
    while not expert.pushing:
        before = copy.deepcopy(expert)
        action = np.asarray(expert.act(ep.obs), dtype=float)
        assert not ep.tick(action), "the expert never started a push"
    before = copy.deepcopy(expert)
    action = np.asarray(expert.act(ep.obs), dtype=float)
    j_candies = sensitivity.expert_jacobian(before, ep.obs, "candies", list(range(6)), 0.002, action)
    j_pusher = sensitivity.expert_jacobian(before, ep.obs, "ee_pos", [0, 1], 0.002, action)
    env.close()
    block = j_candies[:, 2 * expert.active : 2 * expert.active + 2]
    np.testing.assert_allclose(block, np.eye(2), atol=0.15)  # the push target moves with the candy
    assert np.abs(np.delete(j_candies, [2 * expert.active, 2 * expert.active + 1], axis=1)).max() < 1e-9
    assert np.abs(j_pusher).max() < 1e-9  # and does not depend on where the pusher is


def test_the_summary_tells_a_follower_from_a_copycat():
    rng = np.random.default_rng(0)
    expert = np.repeat(np.eye(2)[None], 20, axis=0) * rng.uniform(0.8, 1.2, (20, 1, 1))
    follower = sensitivity.summarise(expert, expert.copy())
    assert follower["followed"] == 1.0 and follower["unexpected_gain"] == 0.0
    half = sensitivity.summarise(expert, 0.5 * expert)
    assert abs(half["followed"] - 0.5) < 1e-9
    copycat = sensitivity.summarise(np.zeros((20, 2, 2)), np.repeat(np.eye(2)[None], 20, axis=0))
    assert copycat["followed"] is None and abs(copycat["unexpected_gain"] - np.sqrt(2)) < 1e-9
    assert copycat["expert_gain"] == 0.0 and abs(copycat["policy_gain"] - np.sqrt(2)) < 1e-9
