"""A scripted Push-T expert: push primitives chosen by simulating each one in a copy of gym-pusht's pymunk space.

Diffusion Policy's 206 human demonstrations cannot be downloaded here, so demonstrations come from this expert.
It reads the simulator's privileged state (the T's pose and velocity, the agent's, Dynamic Push-T's ball) and
acts as a person with a mouse does: it moves the target point around the T to a contact point, then pushes
through it. Each decision:

1. candidates: contact points along the T's outline (its 8 edges), each pushed along the inward normal or 25
   degrees to either side, by a few depths;
2. each candidate's target path: from the current target, straight to a stand-off point beside the contact or,
   where that line would hit the T, around the T's outline (inflated by the agent's radius) on the shorter side,
   then the push; resampled at a hand's speed (a constant distance a 10 Hz tick, slower while pushing, and
   shallower and slower again near the goal);
3. every path is run in a shadow copy of the space (gym-pusht's PD controller and physics, the ball included),
   and the one whose end leaves the T's 8 keypoints nearest the goal's (mean distance, plus a small cost a
   tick) is executed, whole, before the next decision.

The expert's own random stream (`experts.expert_rng`) varies its hand speed per episode, so demonstrations do
not all move alike.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .experts import expert_rng
from .pusht_space import AGENT_RADIUS, WORKSPACE, add_ball

# The T's outline in its body frame (gym-pusht's add_tee, scale 30): (start, end, outward normal) per edge.
T_OUTLINE = [
    ((-60.0, 0.0), (60.0, 0.0), (0.0, -1.0)),
    ((60.0, 0.0), (60.0, 30.0), (1.0, 0.0)),
    ((60.0, 30.0), (15.0, 30.0), (0.0, 1.0)),
    ((15.0, 30.0), (15.0, 120.0), (1.0, 0.0)),
    ((15.0, 120.0), (-15.0, 120.0), (0.0, 1.0)),
    ((-15.0, 120.0), (-15.0, 30.0), (-1.0, 0.0)),
    ((-15.0, 30.0), (-60.0, 30.0), (0.0, 1.0)),
    ((-60.0, 30.0), (-60.0, 0.0), (-1.0, 0.0)),
]
# gym-pusht's get_keypoints order: the bar's 4 vertices, then the stem's
T_KEYPOINTS = np.array(
    [[-60, 30], [60, 30], [60, 0], [-60, 0], [-15, 30], [-15, 120], [15, 120], [15, 30]], dtype=np.float64
)
GOAL_POSE = (256.0, 256.0, math.pi / 4)  # gym-pusht's goal_pose
STANDOFF = AGENT_RADIUS + 6.0  # the agent's centre beside the contact point before a push
CLEARANCE = AGENT_RADIUS + 10.0  # how far from the T the detour runs
PUSH_ANGLES = (0.0, math.radians(25), -math.radians(25))
COST_PER_TICK = 0.04  # keypoint units a tick of time is worth
FINE_ERROR = 20.0  # nearer the goal than this (mean keypoint distance), pushes are shallower and slower


def keypoints(x: float, y: float, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return T_KEYPOINTS @ np.array([[c, s], [-s, c]]) + (x, y)


GOAL_KEYPOINTS = keypoints(*GOAL_POSE)


def keypoint_error(x: float, y: float, angle: float) -> float:
    """Mean distance of the T's 8 keypoints from the goal's (env units)."""
    return float(np.linalg.norm(keypoints(x, y, angle) - GOAL_KEYPOINTS, axis=1).mean())


def resample(points: list[np.ndarray], step: float) -> list[np.ndarray]:
    """Points every `step` along the polyline (its last point included)."""
    out, carry = [], 0.0
    for a, b in zip(points[:-1], points[1:]):
        seg = float(np.linalg.norm(b - a))
        if seg < 1e-9:
            continue
        d = step - carry
        while d <= seg:
            out.append(a + (b - a) * (d / seg))
            d += step
        carry = seg - (d - step)
    if not out or np.linalg.norm(out[-1] - points[-1]) > 1e-6:
        out.append(points[-1].copy())
    return out


class Shadow:
    """A second gym-pusht space the expert plans in: state copied in, gym-pusht's control law and physics run."""

    def __init__(self, task: Any):
        from gym_pusht.envs.pusht import PushTEnv

        self.env = PushTEnv(obs_type="state")
        self.env.reset(seed=0)
        self.ball = None
        if task.dynamic:
            self.ball = add_ball(self.env.space, (0.0, 0.0), (1.0, 0.0))  # placed by load()

    def load(self, state: tuple) -> None:
        e = self.env
        (ap, av, bp, ba, bv, bw, ball) = state
        e.agent.position, e.agent.velocity = ap, av
        e.block.angle = ba  # before the position: pymunk turns a body about its centre of gravity
        e.block.position = bp
        e.block.velocity, e.block.angular_velocity = bv, bw
        if self.ball is not None and ball is not None:
            self.ball.position, self.ball.velocity = ball
        e.space.reindex_shapes_for_body(e.block)

    def run(self, targets: list[np.ndarray]) -> float:
        """Run the targets at 10 Hz from the loaded state; the keypoint error at the end."""
        e = self.env
        agent, space, kp, kv, dt = e.agent, e.space, e.k_p, e.k_v, e.dt
        n = int(1 / (dt * e.control_hz))
        for t in targets:
            tx, ty = float(t[0]), float(t[1])
            for _ in range(n):
                px, py = agent.position
                vx, vy = agent.velocity
                agent.velocity = (vx + (kp * (tx - px) - kv * vx) * dt, vy + (kp * (ty - py) - kv * vy) * dt)
                space.step(dt)
        b = e.block
        return keypoint_error(b.position.x, b.position.y, b.angle)


def snapshot(env: Any, ball: Any) -> tuple:
    return (
        tuple(env.agent.position),
        tuple(env.agent.velocity),
        tuple(env.block.position),
        float(env.block.angle),
        tuple(env.block.velocity),
        float(env.block.angular_velocity),
        None if ball is None else (tuple(ball.position), tuple(ball.velocity)),
    )


class PushTExpert:
    def __init__(self, task: Any, seed: int | None = None):
        self.task = task
        rng = expert_rng(seed)
        self.travel_step = float(rng.uniform(14.0, 20.0))  # units a tick: 140-200 units/s, a hand's speed
        self.push_step = float(rng.uniform(7.0, 10.0))
        self.shadow = Shadow(task)
        self.plan: list[np.ndarray] = []
        self.last: np.ndarray | None = None

    def act(self, obs: dict) -> np.ndarray:
        if self.last is None:
            self.last = np.asarray(self.task.env.agent.position, dtype=np.float64)
        if not self.plan:
            self.plan = self.decide()
        self.last = self.plan.pop(0)
        return np.clip(self.last, 0.0, WORKSPACE).astype(np.float32)

    def decide(self) -> list[np.ndarray]:
        env = self.task.env
        state = snapshot(env, getattr(self.task, "ball", None))
        best, best_cost = None, math.inf
        for path in self.candidates(env):
            self.shadow.load(state)
            cost = self.shadow.run(path) + COST_PER_TICK * len(path)
            if cost < best_cost:
                best, best_cost = path, cost
        return best if best is not None else [self.last.copy()]

    def candidates(self, env: Any) -> list[list[np.ndarray]]:
        from gym_pusht.envs.pusht import pymunk_to_shapely

        block = env.block
        x, y, angle = block.position.x, block.position.y, block.angle
        c, s = math.cos(angle), math.sin(angle)
        rot = np.array([[c, -s], [s, c]])
        body = pymunk_to_shapely(block, block.shapes)
        keep_out = body.buffer(AGENT_RADIUS + 2.0)
        ring = body.buffer(CLEARANCE).exterior
        start = self.last.copy()
        near = keypoint_error(x, y, angle) < FINE_ERROR
        depths = (3.0, 8.0, 20.0) if near else (8.0, 20.0, 40.0)
        push_step = self.push_step * (0.5 if near else 1.0)
        paths = []
        for a, b, n in T_OUTLINE:
            a, b, n = np.array(a), np.array(b), np.array(n)
            length = float(np.linalg.norm(b - a))
            k = max(2, int(round(length / 30.0)))
            for f in (np.arange(k) + 0.5) / k:
                p = rot @ (a + (b - a) * f) + (x, y)
                normal = rot @ n
                for theta in PUSH_ANGLES:
                    cs, sn = math.cos(theta), math.sin(theta)
                    push = -np.array([cs * normal[0] - sn * normal[1], sn * normal[0] + cs * normal[1]])
                    stand = p - push * STANDOFF
                    if not (0 <= stand[0] <= WORKSPACE and 0 <= stand[1] <= WORKSPACE):
                        continue
                    approach = self.route(start, stand, keep_out, ring)
                    if approach is None:
                        continue
                    for depth in depths:
                        stroke = resample([stand, p + push * depth], push_step)
                        paths.append(approach + stroke)
        return paths

    def route(self, start: np.ndarray, goal: np.ndarray, keep_out: Any, ring: Any) -> list[np.ndarray] | None:
        """Target points from `start` to `goal` that keep the agent off the T: straight, or around it."""
        from shapely.geometry import LineString, Point

        if keep_out.contains(Point(goal)):
            return None
        pts = [start]
        if keep_out.contains(Point(start)):  # just pushed: back away to the detour ring first
            pts.append(np.array(ring.interpolate(ring.project(Point(start))).coords[0]))
        if LineString([pts[-1], goal]).intersects(keep_out):
            total = ring.length
            d0, d1 = ring.project(Point(pts[-1])), ring.project(Point(goal))
            forward = (d1 - d0) % total
            step = 12.0
            if forward <= total - forward:
                ds = d0 + np.arange(step, forward, step)
            else:
                ds = d0 - np.arange(step, total - forward, step)
            pts += [np.array(ring.interpolate(d % total).coords[0]) for d in ds]
        pts.append(goal)
        return resample(pts, self.travel_step)
