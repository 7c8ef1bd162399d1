"""UR5 kinematics (Universal Robots' published DH parameters) and its MJCF.

The MJCF chain is built directly from the standard DH table: body k+1 sits at
Tz(d_k) Tx(a_k) Rx(alpha_k) in body k, and joint k+1 turns about body k+1's z axis.
So the MJCF forward kinematics equals the DH forward kinematics with zero joint
offsets (tests/test_sim_kinematics.py checks it at random configurations).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Universal Robots UR5 (CB-series) DH parameters, metres / radians.
DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
LINK_MASS = np.array([3.7, 8.393, 2.275, 1.219, 1.219, 0.1879])
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
# +-2 pi on every joint except the elbow (+-pi), as on the real arm's default limits.
JOINT_LIMIT = np.array([2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
JOINT_SPEED_LIMIT = np.full(6, np.pi)  # rad/s
JOINT_TORQUE_LIMIT = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])  # N m (UR5 data sheet)
# Position-servo gains (N m / rad) and damping (N m s / rad) of the joint controllers.
SERVO_KP = np.array([4000.0, 4000.0, 3000.0, 600.0, 600.0, 400.0])
SERVO_KV = np.array([200.0, 200.0, 120.0, 25.0, 25.0, 15.0])
ARMATURE = np.array([0.3, 0.3, 0.2, 0.05, 0.05, 0.05])
# A comfortable tool-down configuration in front of the base (the tasks' start pose is IK'd from here).
HOME_Q = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH: Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_fk(q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """Flange pose (4x4) in the base frame (or in the world when `base` is the base's 4x4 pose)."""
    q = np.asarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"dh_fk expects 6 joint angles, got shape {q.shape}")
    T = np.eye(4) if base is None else np.array(base, dtype=float)
    for k in range(6):
        T = T @ dh_transform(q[k], DH_D[k], DH_A[k], DH_ALPHA[k])
    return T


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _rod_inertia(mass: float, length: float, radius: float) -> np.ndarray:
    """Diagonal inertia of a solid cylinder along local x with the given mass."""
    ix = 0.5 * mass * radius**2
    iyz = mass * (3 * radius**2 + length**2) / 12.0
    return np.array([ix, iyz, iyz])


def arm_xml(tool_xml: str, base_pos: Sequence[float] = (0.0, 0.0, 0.0), base_yaw: float = 0.0) -> str:
    """MJCF <body> of the UR5 on its pedestal, with `tool_xml` (bodies/geoms/sites) inside the flange frame.

    The flange frame is DH frame 6: its z axis points out of the tool flange. Only tool geoms
    should collide (arm link geoms have contype = conaffinity = 0), which is how the tasks keep
    the arm from snagging the scene; the controller keeps the tool above the table.
    """
    radii = [0.06, 0.054, 0.045, 0.04, 0.04, 0.035]
    colours = [
        "0.2 0.4 0.7 1",
        "0.75 0.75 0.78 1",
        "0.75 0.75 0.78 1",
        "0.2 0.4 0.7 1",
        "0.2 0.4 0.7 1",
        "0.3 0.3 0.3 1",
    ]
    qw, qz = np.cos(base_yaw / 2), np.sin(base_yaw / 2)
    out = [
        f'<body name="ur5_base" pos="{_fmt(base_pos)}" quat="{qw:.9g} 0 0 {qz:.9g}">',
        '<geom name="base_geom" type="cylinder" size="0.075 0.03" pos="0 0 0.03" rgba="0.2 0.2 0.2 1" '
        'contype="0" conaffinity="0"/>',
    ]
    for k in range(6):
        if k == 0:
            pos, quat = np.zeros(3), np.array([1.0, 0, 0, 0])
        else:
            pos = np.array([DH_A[k - 1], 0.0, DH_D[k - 1]])
            quat = np.array([np.cos(DH_ALPHA[k - 1] / 2), np.sin(DH_ALPHA[k - 1] / 2), 0.0, 0.0])
        # Geometry of link k+1 (in its own frame, which rotates with joint k+1): a drum about the
        # joint axis, a segment along z to d_{k+1}, then along x to a_{k+1} (where the next joint sits).
        d, a, r = DH_D[k], DH_A[k], radii[k]
        length = abs(d) + abs(a) + 1e-3
        com = np.array([a / 2, 0.0, d / 2 if a == 0 else d])
        inertia = _rod_inertia(LINK_MASS[k], length, r) + 1e-4
        lim = JOINT_LIMIT[k]
        out.append(f'<body name="link{k + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}" gravcomp="1">')
        out.append(f'<inertial pos="{_fmt(com)}" mass="{LINK_MASS[k]}" diaginertia="{_fmt(inertia)}"/>')
        out.append(
            f'<joint name="{JOINT_NAMES[k]}" type="hinge" axis="0 0 1" range="{-lim:.9g} {lim:.9g}" '
            f'armature="{ARMATURE[k]}" damping="0.5"/>'
        )
        g = f'contype="0" conaffinity="0" rgba="{colours[k]}"'
        out.append(f'<geom type="cylinder" size="{r:.4g} {r * 1.1:.4g}" {g}/>')
        if abs(d) > 1e-9:
            out.append(f'<geom type="capsule" fromto="0 0 0 0 0 {d:.9g}" size="{r * 0.8:.4g}" {g}/>')
        if abs(a) > 1e-9:
            out.append(f'<geom type="capsule" fromto="0 0 {d:.9g} {a:.9g} 0 {d:.9g}" size="{r * 0.8:.4g}" {g}/>')
    # Flange frame (DH frame 6) is Tz(d6) in link6.
    out.append(f'<body name="flange" pos="0 0 {DH_D[5]:.9g}" gravcomp="1">')
    out.append('<site name="flange_site" size="0.005" rgba="1 0 0 0"/>')
    out.append(tool_xml)
    out.append("</body>")
    out.append("</body>" * 6)
    out.append("</body>")
    return "\n".join(out)


def actuators_xml() -> str:
    lines = ["<actuator>"]
    for k in range(6):
        lim = JOINT_LIMIT[k]
        lines.append(
            f'<position name="act_{JOINT_NAMES[k]}" joint="{JOINT_NAMES[k]}" kp="{SERVO_KP[k]}" kv="{SERVO_KV[k]}" '
            f'ctrlrange="{-lim:.9g} {lim:.9g}" forcerange="{-JOINT_TORQUE_LIMIT[k]} {JOINT_TORQUE_LIMIT[k]}"/>'
        )
    lines.append("</actuator>")
    return "\n".join(lines)
