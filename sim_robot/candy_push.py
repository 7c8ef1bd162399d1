"""Candy Push (paper Table 4) and its dynamic variant.

Three small candies (cylinders, r = 1.2 cm) are placed at random, at least 4 cm apart, in a 20 cm x 20 cm
area; a round pusher on the flange pushes them into a marked 12 cm x 12 cm goal zone in front of the
area (towards -y). Success: every candy's centre inside the goal zone.

Action: (x, y) world-frame TCP target, metres; the pusher stays at a fixed height (bottom 4 mm above
the table) and fixed yaw. Observation (low-dim):
  ee_pos  (3,)  TCP position, world frame, m
  candies (6,)  x, y of candy 0, 1, 2, absolute world frame, m (the goal zone is fixed, so absolute
                positions already say where each candy is relative to it)
candy_push_dynamic adds a ball (r = 2 cm) sliding at constant speed in the candy area and bouncing
off its borders; it knocks candies around (it does not touch the pusher), and adds
  ball    (2,)  x, y of the ball, world frame, m
"""

from __future__ import annotations

import numpy as np

from .base import TABLE_TOP, UR5Env
from .experts import HumanNoise, expert_rng

CANDY_R = 0.012
CANDY_HALF_H = 0.008
PUSHER_R = 0.015
TOOL_LEN = 0.12
PUSH_Z = TABLE_TOP + 0.004
AREA_LOW = np.array([0.40, -0.05])
AREA_HIGH = np.array([0.60, 0.15])
GOAL_CENTER = np.array([0.50, -0.17])
GOAL_HALF = 0.06
N_CANDIES = 3
BALL_R = 0.02
BALL_SPEED = 0.05
BALL_LOW = AREA_LOW - 0.02
BALL_HIGH = AREA_HIGH + 0.02


class CandyPushEnv(UR5Env):
    name = "candy_push"
    action_dim = 2
    time_limit = 25.0
    dynamic = False

    def _tool_xml(self) -> str:
        return f"""
<body name="tool">
  <site name="tool_site" size="0.004" rgba="0 0 0 0"/>
  <geom name="pusher_rod" type="cylinder" fromto="0 0 0 0 0 {TOOL_LEN - 0.02}" size="0.008" rgba="0.7 0.7 0.7 1"
        contype="0" conaffinity="0" mass="0.05"/>
  <geom name="pusher" type="cylinder" size="{PUSHER_R} 0.01" pos="0 0 {TOOL_LEN - 0.01}" rgba="0.9 0.3 0.2 1"
        friction="0.3 0.005 0.0001" mass="0.05"/>
  <site name="tcp" pos="0 0 {TOOL_LEN}" size="0.003" rgba="0 0 0 0"/>
</body>"""

    def _scene_xml(self) -> str:
        colours = ["0.95 0.8 0.1 1", "0.2 0.7 0.3 1", "0.6 0.2 0.8 1"]
        xml = [
            f'<geom name="goal_zone" type="box" size="{GOAL_HALF} {GOAL_HALF} 0.0005" '
            f'pos="{GOAL_CENTER[0]} {GOAL_CENTER[1]} {TABLE_TOP + 0.0005}" rgba="0.2 0.5 0.9 0.6" '
            'contype="0" conaffinity="0"/>'
        ]
        for i in range(N_CANDIES):
            xml.append(
                f'<body name="candy{i}" pos="0.5 0 {TABLE_TOP + CANDY_HALF_H}">'
                "<freejoint/>"
                f'<geom name="candy{i}_geom" type="cylinder" size="{CANDY_R} {CANDY_HALF_H}" mass="0.01" '
                f'rgba="{colours[i]}" friction="0.4 0.005 0.0001" contype="3" conaffinity="3"/></body>'
            )
        if self.dynamic:
            xml.append(
                f'<body name="ball" mocap="true" pos="0.5 0.05 {TABLE_TOP + BALL_R}">'
                f'<geom name="ball_geom" type="sphere" size="{BALL_R}" rgba="0.9 0.1 0.1 1" '
                # a soft contact: a candy caught between the kinematic ball and the pusher
                # is squeezed out gently instead of being shot off the table
                'contype="2" conaffinity="2" solref="0.05 1" solimp="0.5 0.9 0.01" friction="0.2 0.005 0.0001"/>'
                "</body>"
            )
        return "\n".join(xml)

    # -- spec ----------------------------------------------------------------------------------
    def _lowdim_spec(self) -> dict[str, int]:
        spec = {"ee_pos": 3, "candies": 2 * N_CANDIES}
        if self.dynamic:
            spec["ball"] = 2
        return spec

    @property
    def action_low(self) -> np.ndarray:
        return np.array([0.32, -0.28])

    @property
    def action_high(self) -> np.ndarray:
        return np.array([0.68, 0.26])

    def _action_to_target(self, action):
        return np.array([action[0], action[1], PUSH_Z]), 0.0

    # -- episode -------------------------------------------------------------------------------
    def _randomize(self) -> None:
        pts: list[np.ndarray] = []
        while len(pts) < N_CANDIES:
            p = self.rng.uniform(AREA_LOW, AREA_HIGH)
            if all(np.linalg.norm(p - q) >= 0.04 for q in pts):
                pts.append(p)
        self._candy_qadr = []
        for i, p in enumerate(pts):
            jid = self.model.body_jntadr[self.model.body(f"candy{i}").id]
            adr = self.model.jnt_qposadr[jid]
            self._candy_qadr.append(adr)
            yaw = self.rng.uniform(-np.pi, np.pi)
            self.data.qpos[adr : adr + 7] = [
                p[0],
                p[1],
                TABLE_TOP + CANDY_HALF_H,
                np.cos(yaw / 2),
                0,
                0,
                np.sin(yaw / 2),
            ]
        if self.dynamic:
            self._ball_mocap = self.model.body_mocapid[self.model.body("ball").id]
            while True:
                b = self.rng.uniform(BALL_LOW + BALL_R, BALL_HIGH - BALL_R)
                if all(np.linalg.norm(b - q) >= BALL_R + CANDY_R + 0.01 for q in pts):
                    break
            ang = self.rng.uniform(-np.pi, np.pi)
            self._ball_pos = b
            self._ball_vel = BALL_SPEED * np.array([np.cos(ang), np.sin(ang)])
            self.data.mocap_pos[self._ball_mocap] = [b[0], b[1], TABLE_TOP + BALL_R]

    def _start_pose(self):
        x = 0.5 + self.rng.uniform(-0.05, 0.05)
        y = 0.22 + self.rng.uniform(-0.01, 0.02)
        return np.array([x, y, PUSH_Z]), 0.0

    def _before_physics(self) -> None:
        if not self.dynamic:
            return
        dt = self.model.opt.timestep
        p = self._ball_pos + self._ball_vel * dt
        for k in range(2):  # elastic bounce off the borders of its box, constant speed
            lo, hi = BALL_LOW[k] + BALL_R, BALL_HIGH[k] - BALL_R
            if p[k] < lo:
                p[k], self._ball_vel[k] = 2 * lo - p[k], abs(self._ball_vel[k])
            elif p[k] > hi:
                p[k], self._ball_vel[k] = 2 * hi - p[k], -abs(self._ball_vel[k])
        self._ball_pos = p
        self.data.mocap_pos[self._ball_mocap, :2] = p

    def candy_xy(self) -> np.ndarray:
        return np.array([self.data.qpos[a : a + 2] for a in self._candy_qadr])

    def _lowdim_obs(self):
        obs = {"ee_pos": self.controller.tcp_pos().copy(), "candies": self.candy_xy().ravel()}
        if self.dynamic:
            obs["ball"] = self._ball_pos.copy()
        return obs

    def _in_goal(self) -> np.ndarray:
        return np.all(np.abs(self.candy_xy() - GOAL_CENTER) <= GOAL_HALF, axis=1)

    def _is_success(self) -> bool:
        return bool(self._in_goal().all())

    def _reward(self) -> float:
        return float(self._in_goal().mean())

    def _extra_metrics(self):
        return {"candies_in_goal": float(self._in_goal().sum())}

    def make_expert(self, seed: int | None = None) -> CandyPushExpert:
        return CandyPushExpert(expert_rng(seed), dynamic=self.dynamic, control_hz=self.control_hz)


class CandyPushDynamicEnv(CandyPushEnv):
    name = "candy_push_dynamic"
    dynamic = True
    time_limit = 30.0


def _seg_point_dist(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip(np.dot(c - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - c))


class CandyPushExpert:
    """Closed-loop pushing: pick the candy nearest the goal, go behind it (around any candy in the way),
    push it along the line to its spot in the goal, re-approach whenever it slips off the pusher."""

    contact = CANDY_R + PUSHER_R

    def __init__(self, rng: np.random.Generator, dynamic: bool = False, control_hz: float = 10.0):
        self.rng = rng
        self.dynamic = dynamic
        self.control_hz = control_hz
        self.noise = HumanNoise(rng, 2, tremor_std=0.001)
        self.v_push = float(rng.uniform(0.08, 0.12))
        self.v_move = float(rng.uniform(0.15, 0.22))
        self.reset()

    def reset(self) -> None:
        self.active: int | None = None
        self.pushing = False
        self.last: np.ndarray | None = None
        self.waypoint: np.ndarray | None = None
        self.wp_ticks = 0
        self.approach_ticks = 0

    def push_axis(self, obs: dict) -> tuple[int, np.ndarray]:
        """The candy being worked on and the unit direction it is pushed in (towards its spot in the goal)."""
        c = np.asarray(obs["candies"], dtype=float).reshape(-1, 2)[self.active]
        d = self._spot(c) - c
        return self.active, d / max(np.linalg.norm(d), 1e-9)

    def _spot(self, c: np.ndarray) -> np.ndarray:
        return np.array([np.clip(c[0], GOAL_CENTER[0] - 0.03, GOAL_CENTER[0] + 0.03), GOAL_CENTER[1] - 0.015])

    def act(self, obs: dict) -> np.ndarray:
        p = np.asarray(obs["ee_pos"], dtype=float)[:2]
        cs = np.asarray(obs["candies"], dtype=float).reshape(-1, 2)
        if self.last is None:
            self.last = p.copy()
        inside = np.all(np.abs(cs - GOAL_CENTER) <= GOAL_HALF - 0.02, axis=1)
        if self.active is None or inside[self.active]:
            todo = [i for i in range(len(cs)) if not inside[i]]
            self.pushing = False
            if not todo:  # all delivered: back off a little and wait
                self.active = None
                self.last = self.last + np.array([0.0, 0.3 / self.control_hz]) * 0.2
                return self.last.astype(np.float32)
            self.active = min(todo, key=lambda i: np.linalg.norm(cs[i] - GOAL_CENTER))
            self.waypoint, self.approach_ticks = None, 0
        if self.noise.hesitating():
            return self.last.astype(np.float32)
        c = cs[self.active]
        d = self._spot(c) - c
        d /= max(np.linalg.norm(d), 1e-9)
        behind = c - d * (self.contact + 0.004)
        rel = p - c
        lateral = abs(rel[0] * d[1] - rel[1] * d[0])
        along = -np.dot(rel, d)  # > 0 when the pusher is behind the candy
        speed = self.noise.speed
        if self.pushing and (lateral > 0.011 or along < 0.012 or np.linalg.norm(rel) > self.contact + 0.03):
            self.pushing = False  # slipped off: re-approach
        if not self.pushing and np.linalg.norm(p - behind) < 0.01 and along > 0:
            self.pushing, self.waypoint, self.approach_ticks = True, None, 0
        if self.pushing:
            step = self.v_push * speed / self.control_hz
            target = c - d * self.contact + d * step
        else:
            goal = c - d * (self.contact + 0.012)
            self.approach_ticks += 1
            if self.waypoint is not None:  # keep a chosen detour until reached (no dithering between two)
                self.wp_ticks += 1
                if np.linalg.norm(p - self.waypoint) < 0.008 or self.wp_ticks > 25:
                    self.waypoint = None
            if self.waypoint is None:
                # after 6 s of failed approaches go straight: nudging a candy aside beats circling forever
                wp = goal if self.approach_ticks % 80 > 60 else self._route(p, goal, cs)
                if wp is not goal:
                    self.waypoint, self.wp_ticks = wp, 0
            target = goal if self.waypoint is None else self.waypoint
            v = self.v_move * speed / self.control_hz
            delta = target - p
            n = np.linalg.norm(delta)
            if n > v:
                target = p + delta * (v / n)
        target = target + self.noise.tremor()
        self.last = target
        return target.astype(np.float32)

    def _route(self, p: np.ndarray, goal: np.ndarray, cs: np.ndarray) -> np.ndarray:
        """Next waypoint from p to goal that keeps the pusher clear of every candy."""
        clear = self.contact + 0.006
        blockers = [c for c in cs if _seg_point_dist(p, goal, c) < clear and np.linalg.norm(goal - c) > 1e-6]
        if not blockers:
            return goal
        c = min(blockers, key=lambda c: np.linalg.norm(c - p))
        to_goal = goal - p
        n = np.array([-to_goal[1], to_goal[0]])
        n /= max(np.linalg.norm(n), 1e-9)
        first = 1.0 if np.dot(p - c, n) >= 0 else -1.0
        for side in (first, -first):  # the nearer side first, unless another candy sits there
            wp = c + side * n * (self.contact + 0.02)
            if all(np.linalg.norm(wp - o) >= clear for o in cs):
                return wp
        return goal
