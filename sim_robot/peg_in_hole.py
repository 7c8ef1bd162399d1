"""Peg-in-Hole (paper Table 4): insert a round peg into a round hole whose position varies.

A block (10 cm square, top 5 cm above the table) with a vertical round hole (16-sided, inscribed radius
11.2 mm, 4 cm deep) is placed at random in a 12 cm x 12 cm area. The peg (radius 10 mm, hemispherical
tip, so 1.2 mm radial clearance) is on the flange. The observation only gives a noisy estimate of the
hole (a per-episode bias, sd 3 mm per axis and clipped to 7 mm, plus 0.3 mm per-step jitter), so the
peg usually lands on the rim and must be corrected from contact: the wrist force-torque reading
shows which way the rim pushes the rounded tip. Success: the tip 3 cm deep inside the hole.

Action: (x, y, z) world-frame peg-tip target, m (tool pointing down, fixed yaw).
Observation (low-dim):
  ee_pos   (3,)  peg-tip position, world frame, m
  hole_est (2,)  noisy estimate of the hole centre x, y, world frame, m
  ft       (6,)  wrist force (N) and torque (N m) the environment exerts on the peg, world frame,
                 tared at reset, with sensor noise (0.1 N, 0.005 N m)
"""

from __future__ import annotations

import numpy as np

from .base import TABLE_TOP, UR5Env
from .experts import HumanNoise, expert_rng

PEG_R = 0.010
PEG_LEN = 0.11
HOLE_R = 0.0112  # inscribed radius of the 16-gon
HOLE_SIDES = 16
BLOCK_TOP = TABLE_TOP + 0.05
HOLE_DEPTH = 0.04
INSERT_DEPTH = 0.03
BLOCK_HALF = 0.05
HOLE_AREA_LOW = np.array([0.44, -0.06])
HOLE_AREA_HIGH = np.array([0.56, 0.06])
EST_BIAS_SD, EST_BIAS_MAX, EST_JITTER = 0.003, 0.007, 0.0003
FORCE_NOISE, TORQUE_NOISE = 0.1, 0.005


class PegInHoleEnv(UR5Env):
    name = "peg_in_hole"
    action_dim = 3
    time_limit = 25.0
    scene_camera_target = (0.42, 0.0, 0.04)

    def _tool_xml(self) -> str:
        return f"""
<body name="tool">
  <site name="tool_site" size="0.004" rgba="0 0 0 0"/>
  <geom name="peg_rod" type="cylinder" fromto="0 0 0 0 0 0.03" size="0.012" rgba="0.3 0.3 0.3 1" mass="0.05"
        contype="0" conaffinity="0"/>
  <geom name="peg" type="capsule" fromto="0 0 0.03 0 0 {PEG_LEN - PEG_R}" size="{PEG_R}" rgba="0.85 0.65 0.2 1"
        mass="0.08" friction="0.3 0.005 0.0001" condim="3"/>
  <site name="tcp" pos="0 0 {PEG_LEN}" size="0.003" rgba="0 0 0 0"/>
</body>"""

    def _scene_xml(self) -> str:
        z_wall = BLOCK_TOP - HOLE_DEPTH / 2
        g = 'rgba="0.3 0.55 0.35 1" friction="0.3 0.005 0.0001"'
        xml = [
            '<body name="block" mocap="true" pos="0.5 0 0">',
            f'<geom name="block_floor" type="box" size="{BLOCK_HALF} {BLOCK_HALF} {(BLOCK_TOP - HOLE_DEPTH) / 2}" '
            f'pos="0 0 {(BLOCK_TOP - HOLE_DEPTH) / 2}" {g}/>',
        ]
        w = 0.012
        half_t = HOLE_R * np.tan(np.pi / HOLE_SIDES) * 1.05 + 0.0005
        for k in range(HOLE_SIDES):
            a = 2 * np.pi * k / HOLE_SIDES
            c = (HOLE_R + w / 2) * np.array([np.cos(a), np.sin(a)])
            xml.append(
                f'<geom name="hole_wall{k}" type="box" size="{w / 2} {half_t + w * np.tan(np.pi / HOLE_SIDES)} '
                f'{HOLE_DEPTH / 2}" pos="{c[0]:.6f} {c[1]:.6f} {z_wall}" euler="0 0 {a:.6f}" {g}/>'
            )
        inner = HOLE_R + 0.008
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            if sx:
                size = ((BLOCK_HALF - inner) / 2, BLOCK_HALF, HOLE_DEPTH / 2)
                pos = (sx * (inner + BLOCK_HALF) / 2, 0.0, z_wall)
            else:
                size = (inner, (BLOCK_HALF - inner) / 2, HOLE_DEPTH / 2)
                pos = (0.0, sy * (inner + BLOCK_HALF) / 2, z_wall)
            xml.append(
                f'<geom type="box" size="{size[0]:.6f} {size[1]:.6f} {size[2]:.6f}" '
                f'pos="{pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f}" {g}/>'
            )
        xml.append("</body>")
        return "\n".join(xml)

    def _extra_xml(self) -> str:
        return '<sensor><force name="ft_force" site="tool_site"/><torque name="ft_torque" site="tool_site"/></sensor>'

    def _lowdim_spec(self):
        return {"ee_pos": 3, "hole_est": 2, "ft": 6}

    @property
    def action_low(self) -> np.ndarray:
        return np.array([0.38, -0.12, BLOCK_TOP - HOLE_DEPTH])

    @property
    def action_high(self) -> np.ndarray:
        return np.array([0.62, 0.12, BLOCK_TOP + 0.12])

    def _action_to_target(self, action):
        return np.asarray(action, dtype=float), 0.0

    def _randomize(self):
        self.hole = self.rng.uniform(HOLE_AREA_LOW, HOLE_AREA_HIGH)
        self.est_bias = np.clip(self.rng.normal(0.0, EST_BIAS_SD, 2), -EST_BIAS_MAX, EST_BIAS_MAX)
        mid = self.model.body_mocapid[self.model.body("block").id]
        self.data.mocap_pos[mid] = [self.hole[0], self.hole[1], TABLE_TOP]
        self._site = self.model.site("tool_site").id
        self._fadr = self.model.sensor_adr[self.model.sensor("ft_force").id]
        self._tadr = self.model.sensor_adr[self.model.sensor("ft_torque").id]

    def _start_pose(self):
        xy = self.hole + self.rng.uniform(-0.06, 0.06, 2)
        return np.array([xy[0], xy[1], BLOCK_TOP + 0.07 + self.rng.uniform(0, 0.03)]), 0.0

    def _raw_wrench(self) -> np.ndarray:
        R = self.data.site_xmat[self._site].reshape(3, 3)
        f = R @ self.data.sensordata[self._fadr : self._fadr + 3]
        t = R @ self.data.sensordata[self._tadr : self._tadr + 3]
        # MuJoCo's force sensor reports what the tool's parent exerts on it; the environment's
        # wrench on the tool is its negative once the tool's own weight is tared off.
        return -np.concatenate([f, t])

    def _after_reset(self):
        self._tare = self._raw_wrench()

    def tip_depth(self) -> float:
        """How far the peg tip is below the block top (m)."""
        return BLOCK_TOP - float(self.controller.tcp_pos()[2])

    def _lowdim_obs(self):
        ft = self._raw_wrench() - self._tare
        ft[:3] += self.rng.normal(0.0, FORCE_NOISE, 3)
        ft[3:] += self.rng.normal(0.0, TORQUE_NOISE, 3)
        est = self.hole + self.est_bias + self.rng.normal(0.0, EST_JITTER, 2)
        return {"ee_pos": self.controller.tcp_pos().copy(), "hole_est": est, "ft": ft}

    def _is_success(self):
        tip = self.controller.tcp_pos()
        return bool(self.tip_depth() >= INSERT_DEPTH and np.linalg.norm(tip[:2] - self.hole) < HOLE_R)

    def _extra_metrics(self):
        return {"insertion_depth": max(0.0, self.tip_depth())}

    def make_expert(self, seed: int | None = None) -> PegInHoleExpert:
        return PegInHoleExpert(expert_rng(seed), control_hz=self.control_hz)


class PegInHoleExpert:
    """Go above the estimated hole, descend until contact, then press gently and follow the rim's lateral
    push (the force on the rounded tip points to the hole); with no lateral cue, spiral outwards.
    Once the tip drops into the hole, push down to full depth."""

    def __init__(self, rng: np.random.Generator, control_hz: float = 10.0):
        self.rng = rng
        self.hz = control_hz
        self.noise = HumanNoise(rng, 2, tremor_std=0.0004, hesitate_prob=0.01)
        self.v_move = float(rng.uniform(0.08, 0.14))
        self.v_down = float(rng.uniform(0.015, 0.025))
        self.aim_err = rng.normal(0.0, 0.001, 2)
        self.phase = "approach"
        self.last = None

    def reset(self) -> None:
        self.phase, self.last = "approach", None

    def _start_insert(self, p):
        self.phase, self.best_z, self.stall = "insert", p[2], 0

    @staticmethod
    def _toward(p, goal, v):
        d = goal - p
        n = np.linalg.norm(d)
        return goal if n <= v else p + d * (v / n)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        p = np.asarray(obs["ee_pos"], dtype=float)
        est = np.asarray(obs["hole_est"], dtype=float) + self.aim_err
        ft = np.asarray(obs["ft"], dtype=float)
        f_xy, f_z = ft[:2], ft[2]
        if self.last is None:
            self.last = p.copy()
        if self.noise.hesitating() and self.phase == "approach":
            return self.last.astype(np.float32)
        speed = self.noise.speed
        if self.phase == "approach":
            goal = np.array([est[0], est[1], BLOCK_TOP + 0.012])
            target = self._toward(p, goal, self.v_move * speed / self.hz)
            if np.linalg.norm(p - goal) < 0.002:
                self.phase, self.xy = "descend", est.copy()
        elif self.phase == "descend":
            target = np.array([self.xy[0], self.xy[1], p[2] - self.v_down * speed / self.hz])
            if p[2] < BLOCK_TOP - 0.003:  # the tip is already in the hole's mouth
                self._start_insert(p)
            elif f_z > 2.0:
                self.phase = "search"
                self.center, self.theta = self.xy.copy(), 0.0
        elif self.phase == "search":
            if p[2] < BLOCK_TOP - 0.003:
                self._start_insert(p)
            if np.linalg.norm(f_xy) > 0.5:  # the rim pushes the tip towards the hole: follow it
                self.xy = self.xy + np.clip(0.0007 * f_xy, -0.0015, 0.0015)
                self.center = self.xy.copy()
                self.theta = 0.0
            else:  # no lateral cue: Archimedean spiral, 3 mm pitch, ~1 cm/s
                r = 0.003 * self.theta / (2 * np.pi)
                self.theta += min(0.8, 0.01 / self.hz / max(r, 0.002))
                self.xy = self.center + r * np.array([np.cos(self.theta), np.sin(self.theta)])
            # press with a few newtons: lower while the push is light, back off when it is hard
            z = p[2] - 0.0015 if f_z < 5.0 else p[2] + (0.0005 if f_z > 9.0 else 0.0)
            target = np.array([self.xy[0], self.xy[1], z])
        else:  # insert: push down, comply sideways; back out and search again if it jams
            self.xy = self.xy + np.clip(0.0005 * f_xy, -0.0012, 0.0012)
            z = p[2] - self.v_down * speed / self.hz if f_z < 12.0 else p[2] + 0.0005
            target = np.array([self.xy[0], self.xy[1], max(z, BLOCK_TOP - INSERT_DEPTH - 0.006)])
            if p[2] < self.best_z - 0.001:
                self.best_z, self.stall = p[2], 0
            else:
                self.stall += 1
            if self.stall > 15:
                self.phase = "search"
                self.center, self.theta = self.xy.copy(), 0.0
                target = np.array([self.xy[0], self.xy[1], BLOCK_TOP + 0.002])
        target = target + np.concatenate([self.noise.tremor(), [0.0]])
        self.last = target
        return target.astype(np.float32)
