"""Differential-IK end-effector controller, run at the physics rate.

Each control tick gives a Cartesian target (tool-centre-point position and yaw, tool pointing
down). Between ticks the Cartesian set-point moves linearly from the previous set-point to the
target (as a servoL with a one-period lookahead), its speed capped at `max_ee_speed`. At every
physics step the set-point error is mapped to joint space with a damped least-squares step on
MuJoCo's site Jacobian (mj_jacSite) taken at the *measured* configuration, so a blocked tool never
winds the targets up; the resulting joint position targets are clipped to the joint range and
rate-limited to the joint speed limit before they go to the position servos.
"""

from __future__ import annotations

import mujoco
import numpy as np

from . import ur5


def tool_down_rotation(yaw: float) -> np.ndarray:
    """World rotation of the TCP frame with its z axis pointing straight down, turned by `yaw` about world z."""
    c, s = np.cos(yaw), np.sin(yaw)
    # columns: x = (c, s, 0), y = (s, -c, 0), z = (0, 0, -1)  (Rz(yaw) @ Rx(pi))
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def rotation_error(R: np.ndarray, R_des: np.ndarray) -> np.ndarray:
    """Small-angle rotation (world frame) taking R to R_des: 0.5 * sum_i R[:, i] x R_des[:, i]."""
    a, b = R.T.tolist(), R_des.T.tolist()  # plain floats: np.cross costs ~25 us a call
    ex = ey = ez = 0.0
    for (a0, a1, a2), (b0, b1, b2) in zip(a, b):
        ex += a1 * b2 - a2 * b1
        ey += a2 * b0 - a0 * b2
        ez += a0 * b1 - a1 * b0
    return np.array([0.5 * ex, 0.5 * ey, 0.5 * ez])


class DiffIKController:
    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        site: str = "tcp",
        physics_hz: float = 500.0,
        control_hz: float = 10.0,
        max_ee_speed: float = 0.25,
        damping: float = 1e-3,
        rot_weight: float = 0.5,
    ):
        self.model, self.data = model, data
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
        if self.site_id < 0:
            raise ValueError(f"model has no site named {site!r}")
        self.qadr = np.array(
            [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ur5.JOINT_NAMES]
        )
        self.dadr = np.array(
            [model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ur5.JOINT_NAMES]
        )
        self.act = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "act_" + n) for n in ur5.JOINT_NAMES]
        )
        self.dt = 1.0 / physics_hz
        self.substeps = int(round(physics_hz / control_hz))
        if self.substeps < 1 or abs(self.substeps * control_hz - physics_hz) > 1e-6:
            raise ValueError(f"physics_hz ({physics_hz}) must be an integer multiple of control_hz ({control_hz})")
        self.max_step = max_ee_speed / control_hz
        self.qmax = ur5.JOINT_LIMIT.copy()
        self.dq_max = ur5.JOINT_SPEED_LIMIT * self.dt
        self.rot_weight = rot_weight
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._J = np.zeros((6, 6))
        self._reg = damping**2 * np.eye(6)
        self._err = np.zeros(6)
        self.reset()

    # -- state ---------------------------------------------------------------------------------
    def reset(self) -> None:
        """Hold the current pose: set-point = measured TCP pose, joint targets = measured joints."""
        self.sp_pos = self.tcp_pos().copy()
        self.sp_yaw = self.tcp_yaw()
        self.start_pos, self.start_yaw = self.sp_pos.copy(), self.sp_yaw
        self.goal_pos, self.goal_yaw = self.sp_pos.copy(), self.sp_yaw
        self.k = self.substeps
        self.q_cmd = self.data.qpos[self.qadr].copy()
        self.data.ctrl[self.act] = self.q_cmd

    def tcp_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.site_id]

    def tcp_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.site_id].reshape(3, 3)

    def tcp_yaw(self) -> float:
        R = self.tcp_rot()
        return float(np.arctan2(R[1, 0], R[0, 0]))

    # -- commands ------------------------------------------------------------------------------
    def set_target(self, pos: np.ndarray, yaw: float | None = None) -> None:
        """New Cartesian target for the end of this control period (speed-capped)."""
        self.start_pos, self.start_yaw = self.sp_pos.copy(), self.sp_yaw
        step = np.asarray(pos, dtype=float) - self.start_pos
        n = np.linalg.norm(step)
        if n > self.max_step:
            step *= self.max_step / n
        self.goal_pos = self.start_pos + step
        if yaw is not None:
            dyaw = (yaw - self.start_yaw + np.pi) % (2 * np.pi) - np.pi
            self.goal_yaw = self.start_yaw + float(np.clip(dyaw, -0.5, 0.5))
        else:
            self.goal_yaw = self.start_yaw
        self.k = 0

    def physics_step(self) -> None:
        """Compute this physics step's joint position targets (call before mj_step)."""
        if self.k < self.substeps:
            self.k += 1
            f = self.k / self.substeps
            self.sp_pos = self.start_pos + f * (self.goal_pos - self.start_pos)
            self.sp_yaw = self.start_yaw + f * (self.goal_yaw - self.start_yaw)
        m, d = self.model, self.data
        err, J = self._err, self._J
        err[:3] = self.sp_pos - self.tcp_pos()
        err[3:] = self.rot_weight * rotation_error(self.tcp_rot(), tool_down_rotation(self.sp_yaw))
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.site_id)
        J[:3] = self._jacp[:, self.dadr]
        J[3:] = self._jacr[:, self.dadr]
        J[3:] *= self.rot_weight
        dq = J.T @ np.linalg.solve(J @ J.T + self._reg, err)
        q_ik = np.minimum(np.maximum(d.qpos[self.qadr] + dq, -self.qmax), self.qmax)
        step = np.minimum(np.maximum(q_ik - self.q_cmd, -self.dq_max), self.dq_max)
        self.q_cmd = self.q_cmd + step
        d.ctrl[self.act] = self.q_cmd


def solve_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    pos: np.ndarray,
    yaw: float,
    q0: np.ndarray,
    site: str = "tcp",
    iters: int = 200,
    tol: float = 1e-6,
) -> np.ndarray:
    """Kinematic IK (no dynamics) for a tool-down pose, used to place the arm at reset. Leaves data at the result."""
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    qadr = np.array(
        [model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ur5.JOINT_NAMES]
    )
    dadr = np.array([model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in ur5.JOINT_NAMES])
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    data.qpos[qadr] = q0
    R_des = tool_down_rotation(yaw)
    for _ in range(iters):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = np.concatenate(
            [pos - data.site_xpos[site_id], rotation_error(data.site_xmat[site_id].reshape(3, 3), R_des)]
        )
        if np.linalg.norm(err) < tol:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site_id)
        J = np.vstack([jacp[:, dadr], jacr[:, dadr]])
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
        data.qpos[qadr] = np.clip(data.qpos[qadr] + dq, -ur5.JOINT_LIMIT, ur5.JOINT_LIMIT)
    else:
        raise RuntimeError(f"IK did not converge to pos={pos}, yaw={yaw} (residual {np.linalg.norm(err):.2e})")
    return data.qpos[qadr].copy()
