"""The simulated UR5: MJCF kinematics vs Universal Robots' DH table, and the differential-IK controller."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import sim_robot
from sim_robot import ur5
from sim_robot.controller import tool_down_rotation


@pytest.fixture(scope="module")
def env():
    e = sim_robot.make("peg_in_hole")
    yield e
    e.close()


def _base_pose(env) -> np.ndarray:
    b = env.model.body("ur5_base").id
    mujoco.mj_kinematics(env.model, env.data)
    T = np.eye(4)
    T[:3, :3] = env.data.xmat[b].reshape(3, 3)
    T[:3, 3] = env.data.xpos[b]
    return T


def test_dh_parameters_are_urs_published_ur5():
    np.testing.assert_allclose(ur5.DH_D, [0.089159, 0, 0, 0.10915, 0.09465, 0.0823])
    np.testing.assert_allclose(ur5.DH_A, [0, -0.425, -0.39225, 0, 0, 0])
    np.testing.assert_allclose(ur5.LINK_MASS, [3.7, 8.393, 2.275, 1.219, 1.219, 0.1879])


def test_mjcf_links_have_the_published_masses_and_limits(env):
    m = env.model
    for k, name in enumerate(ur5.JOINT_NAMES):
        assert m.body_mass[m.body(f"link{k + 1}").id] == pytest.approx(ur5.LINK_MASS[k])
        lo, hi = m.jnt_range[m.joint(name).id]
        assert hi == pytest.approx(ur5.JOINT_LIMIT[k]) and lo == pytest.approx(-ur5.JOINT_LIMIT[k])
    assert env.model.opt.timestep == pytest.approx(1 / 500)


def test_mjcf_fk_matches_dh_fk_at_random_configurations(env):
    m, d = env.model, env.data
    base = _base_pose(env)
    flange = m.site("flange_site").id
    qadr = env.controller.qadr
    rng = np.random.default_rng(0)
    worst_pos, worst_rot = 0.0, 0.0
    for _ in range(100):
        q = rng.uniform(-ur5.JOINT_LIMIT, ur5.JOINT_LIMIT)
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        T = ur5.dh_fk(q, base)
        worst_pos = max(worst_pos, np.linalg.norm(T[:3, 3] - d.site_xpos[flange]))
        worst_rot = max(worst_rot, np.abs(T[:3, :3] - d.site_xmat[flange].reshape(3, 3)).max())
    assert worst_pos < 1e-3
    assert worst_rot < 1e-6


def test_dh_fk_rejects_wrong_shape():
    with pytest.raises(ValueError, match="6 joint angles"):
        ur5.dh_fk(np.zeros(5))


def test_diff_ik_reaches_random_targets_within_limits(env):
    """Drive the real controller (physics at 500 Hz) to random tool-down targets in the workspace."""
    m, d, c = env.model, env.data, env.controller
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    dt = m.opt.timestep
    lim = ur5.JOINT_LIMIT
    errors = []
    for _ in range(12):
        target = rng.uniform([0.35, -0.2, 0.08], [0.65, 0.2, 0.3])
        yaw = float(rng.uniform(-0.5, 0.5))
        for _tick in range(25):  # 2.5 s
            c.set_target(target, yaw)
            for _ in range(c.substeps):
                prev = c.q_cmd.copy()
                c.physics_step()
                mujoco.mj_step(m, d)
                q = d.qpos[c.qadr]
                assert np.all(np.abs(q) <= lim + 1e-9), "joint position limit exceeded"
                assert np.all(np.abs(c.q_cmd) <= lim), "joint target outside the joint range"
                assert np.all(np.abs(c.q_cmd - prev) <= ur5.JOINT_SPEED_LIMIT * dt + 1e-12), "joint speed limit"
        errors.append(np.linalg.norm(c.tcp_pos() - target))
        R_err = c.tcp_rot().T @ tool_down_rotation(yaw)
        assert np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)) < np.radians(1.0)
    assert max(errors) < 5e-3, errors


def test_controller_caps_end_effector_speed(env):
    env.reset(seed=0)
    c = env.controller
    start = c.tcp_pos().copy()
    c.set_target(start + np.array([0.0, 0.2, 0.0]))  # far beyond one tick's reach
    assert np.linalg.norm(c.goal_pos - start) == pytest.approx(c.max_step)
