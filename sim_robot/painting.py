"""Painting (paper Table 4): trace a heart or a circle with a brush on a canvas.

The canvas is a 30 cm x 30 cm board (top 1 cm above the table). Each episode draws the shape (circle
or heart), its size (5-8 cm radius / half-width) and its centre at random. Paint is laid wherever the
brush tip is at or below the canvas surface, with a footprint that widens as the brush is pressed
(radius 2 mm + press depth, at most 8 mm), into a 1 mm/pixel mask; the target is the shape's contour
drawn 10 mm wide in the same mask. Metric: IoU (%) of painted vs target mask, jerk, time.
The episode ends (terminated) once 85% of the target stroke is painted and the brush is lifted
1 cm clear of the canvas; success = terminated with IoU >= 60%.

Convention the expert follows (so a policy can learn it): start at the shape's far point (+x from its
centre, the heart's top cusp), trace towards +y first (counter-clockwise seen from above).

Action: (x, y, z) world-frame brush-tip target, m (tool pointing down, fixed yaw).
Observation (low-dim):
  ee_pos (3,)  brush-tip position, world frame, m
  tool   (2,)  [brush touching the canvas (0/1), fraction of the target stroke painted so far]
  target (4,)  [1 if heart else 0, shape centre x, centre y (world, m), size (m)]
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from .base import TABLE_TOP, UR5Env, add_segment
from .experts import HumanNoise, expert_rng
from .metrics import iou

CANVAS_CENTER = np.array([0.50, 0.0])
CANVAS_HALF = 0.15
CANVAS_TOP = TABLE_TOP + 0.01
PX = 0.001  # m per mask pixel
MASK_N = int(round(2 * CANVAS_HALF / PX))
STROKE_WIDTH = 0.010
BRUSH_LEN = 0.13
MAX_PRESS = 0.006
DONE_COVERAGE = 0.85
SUCCESS_IOU = 60.0


def brush_radius(press: float) -> float:
    return 0.002 + float(np.clip(press, 0.0, MAX_PRESS))


def shape_contour(is_heart: bool, center: np.ndarray, size: float, n: int = 400) -> np.ndarray:
    """Closed contour (n+1, 2) in world xy, starting at the far (+x) point, going towards +y first."""
    t = np.linspace(0.0, 2 * np.pi, n + 1)
    if is_heart:
        hx = 16 * np.sin(t) ** 3
        hy = 13 * np.cos(t) - 5 * np.cos(2 * t) - 2 * np.cos(3 * t) - np.cos(4 * t)
        k = size / 16.0
        pts = np.stack([center[0] + k * (hy + 2.5), center[1] + k * hx], axis=1)
    else:
        pts = np.stack([center[0] + size * np.cos(t), center[1] + size * np.sin(t)], axis=1)
    return pts


def to_px(xy: np.ndarray) -> np.ndarray:
    """World xy -> mask (col, row) pixel coordinates (float)."""
    return (np.asarray(xy) - (CANVAS_CENTER - CANVAS_HALF)) / PX


class PaintingEnv(UR5Env):
    name = "painting"
    action_dim = 3
    time_limit = 30.0

    def _tool_xml(self) -> str:
        g = 'contype="0" conaffinity="0"'
        return f"""
<body name="tool">
  <site name="tool_site" size="0.004" rgba="0 0 0 0"/>
  <geom name="brush_handle" type="cylinder" fromto="0 0 0 0 0 {BRUSH_LEN - 0.025}" size="0.007" rgba="0.55 0.3 0.15 1" mass="0.04" {g}/>
  <geom name="brush_ferrule" type="cylinder" fromto="0 0 {BRUSH_LEN - 0.025} 0 0 {BRUSH_LEN - 0.012}" size="0.006" rgba="0.8 0.8 0.8 1" mass="0.01" {g}/>
  <geom name="brush_tip" type="capsule" fromto="0 0 {BRUSH_LEN - 0.012} 0 0 {BRUSH_LEN - 0.004}" size="0.004" rgba="0.1 0.1 0.5 1" mass="0.002" {g}/>
  <site name="tcp" pos="0 0 {BRUSH_LEN}" size="0.003" rgba="0 0 0 0"/>
</body>"""

    def _scene_xml(self) -> str:
        return (
            f'<geom name="canvas" type="box" size="{CANVAS_HALF} {CANVAS_HALF} 0.005" '
            f'pos="{CANVAS_CENTER[0]} {CANVAS_CENTER[1]} {CANVAS_TOP - 0.005}" rgba="0.96 0.96 0.93 1"/>'
        )

    def _lowdim_spec(self):
        return {"ee_pos": 3, "tool": 2, "target": 4}

    @property
    def action_low(self) -> np.ndarray:
        return np.array([CANVAS_CENTER[0] - CANVAS_HALF, CANVAS_CENTER[1] - CANVAS_HALF, CANVAS_TOP - MAX_PRESS])

    @property
    def action_high(self) -> np.ndarray:
        return np.array([CANVAS_CENTER[0] + CANVAS_HALF, CANVAS_CENTER[1] + CANVAS_HALF, CANVAS_TOP + 0.12])

    def _action_to_target(self, action):
        return np.asarray(action, dtype=float), 0.0

    def _randomize(self):
        self.is_heart = bool(self.rng.random() < 0.5)
        self.size = float(self.rng.uniform(0.05, 0.08))
        span = CANVAS_HALF - self.size - 0.02
        self.center = CANVAS_CENTER + self.rng.uniform(-span, span, 2)
        self.contour = shape_contour(self.is_heart, self.center, self.size)
        self.target_mask = np.zeros((MASK_N, MASK_N), np.uint8)
        pts = np.round(to_px(self.contour) * 16).astype(np.int32)  # 4 fractional bits
        cv2.polylines(
            self.target_mask, [pts], False, 1, thickness=int(round(STROKE_WIDTH / PX)), lineType=cv2.LINE_8, shift=4
        )
        self.target_area = int(self.target_mask.sum())
        self.paint = np.zeros_like(self.target_mask)
        self.strokes: list[list[np.ndarray]] = []
        self._prev_touch: tuple[np.ndarray, float] | None = None

    def _start_pose(self):
        start = self.contour[0] + self.rng.uniform(-0.03, 0.03, 2) + np.array([-0.04, 0.0])
        return np.array([start[0], start[1], CANVAS_TOP + 0.06 + self.rng.uniform(0, 0.02)]), 0.0

    def _after_reset(self):
        self._coverage = 0.0

    def _touching(self, tip) -> bool:
        return bool(tip[2] <= CANVAS_TOP + 1e-4 and np.all(np.abs(tip[:2] - CANVAS_CENTER) <= CANVAS_HALF))

    def _on_record(self):
        tip = self.controller.tcp_pos()
        if not self._touching(tip):
            self._prev_touch = None
            return
        r = brush_radius(CANVAS_TOP - tip[2])
        thick = max(1, int(round(2 * r / PX)))
        p = np.round(to_px(tip[:2]) * 16).astype(np.int32)
        if self._prev_touch is None:
            cv2.circle(self.paint, tuple(int(v) for v in p), int(round(r / PX * 16)), 1, -1, shift=4)
            self.strokes.append([tip.copy()])
        else:
            q = self._prev_touch[0]
            cv2.line(self.paint, tuple(int(v) for v in q), tuple(int(v) for v in p), 1, thickness=thick, shift=4)
            if np.linalg.norm(tip[:2] - self.strokes[-1][-1][:2]) > 0.004:  # rendering samples
                self.strokes[-1].append(tip.copy())
        self._prev_touch = (p, r)

    def _on_control(self):
        self._coverage = float(np.logical_and(self.paint, self.target_mask).sum() / self.target_area)

    def _lowdim_obs(self):
        tip = self.controller.tcp_pos()
        return {
            "ee_pos": tip.copy(),
            "tool": np.array([float(self._touching(tip)), self._coverage]),
            "target": np.array([float(self.is_heart), self.center[0], self.center[1], self.size]),
        }

    def iou_percent(self) -> float:
        return 100.0 * iou(self.paint, self.target_mask)

    def _is_success(self) -> bool:
        return self._finished() and self.iou_percent() >= SUCCESS_IOU

    def _finished(self) -> bool:
        return self._coverage >= DONE_COVERAGE and self.controller.tcp_pos()[2] > CANVAS_TOP + 0.01

    def step(self, action: ArrayLike) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        if not terminated and not truncated and self._finished():
            # The stroke is done but too sloppy for success: the episode still ends here.
            info["metrics"] = self.episode_metrics()
            self._needs_reset = True
            truncated = True
        return obs, reward, terminated, truncated, info

    def _reward(self) -> float:
        return self._coverage

    def _extra_metrics(self):
        return {"iou": self.iou_percent(), "coverage": 100.0 * self._coverage}

    def _decorate_scene(self, scene):
        z = CANVAS_TOP + 0.0004
        guide = self.contour[::10]  # the target contour, faint blue (what an image policy must trace)
        for a, b in zip(guide[:-1], guide[1:]):
            add_segment(scene, [a[0], a[1], z], [b[0], b[1], z], 0.0015, (0.35, 0.55, 0.95, 1.0))
        for stroke in self.strokes:
            pts = stroke if len(stroke) > 1 else stroke * 2
            for a, b in zip(pts[:-1], pts[1:]):
                r = brush_radius(CANVAS_TOP - min(a[2], b[2]))
                add_segment(scene, [a[0], a[1], z + 0.0004], [b[0], b[1], z + 0.0004], r, (0.85, 0.1, 0.1, 1.0))

    def make_expert(self, seed: int | None = None) -> PaintingExpert:
        return PaintingExpert(expert_rng(seed), control_hz=self.control_hz)


class PaintingExpert:
    """Move above the start point, lower the brush, trace the contour at a steady (human-varying) speed
    with slight tremor and a press depth that wanders a little, then lift the brush off."""

    def __init__(self, rng: np.random.Generator, control_hz: float = 10.0):
        self.rng = rng
        self.control_hz = control_hz
        self.noise = HumanNoise(rng, 2, tremor_std=0.0007, hesitate_prob=0.01)
        self.v_trace = float(rng.uniform(0.045, 0.07))
        self.v_move = float(rng.uniform(0.10, 0.15))
        self.press = float(rng.uniform(0.0028, 0.0035))
        self.phase = "approach"
        self.s = 0.0
        self.contour = None
        self.last = None

    def reset(self) -> None:
        self.phase, self.s, self.contour, self.last = "approach", 0.0, None, None

    def _toward(self, p, goal, v):
        d = goal - p
        n = np.linalg.norm(d)
        return goal if n <= v else p + d * (v / n)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        p = np.asarray(obs["ee_pos"], dtype=float)
        is_heart, cx, cy, size = (float(v) for v in obs["target"])
        if self.contour is None:
            self.contour = shape_contour(is_heart > 0.5, np.array([cx, cy]), size, n=800)
            seg = np.linalg.norm(np.diff(self.contour, axis=0), axis=1)
            self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        if self.last is None:
            self.last = p.copy()
        if self.noise.hesitating() and self.phase != "approach":
            return self.last.astype(np.float32)
        speed = self.noise.speed
        down_z = CANVAS_TOP - self.press
        start = self.contour[0]
        if self.phase == "approach":
            goal = np.array([start[0], start[1], CANVAS_TOP + 0.015])
            target = self._toward(p, goal, self.v_move * speed / self.control_hz)
            if np.linalg.norm(p - goal) < 0.003:
                self.phase = "lower"
        elif self.phase == "lower":
            goal = np.array([start[0], start[1], down_z])
            target = self._toward(p, goal, 0.04 / self.control_hz)
            if p[2] < CANVAS_TOP - 0.5 * self.press:
                self.phase = "trace"
        elif self.phase == "trace":
            self.s += self.v_trace * speed / self.control_hz
            end = self.cum[-1] + 0.008  # a little overlap closes the shape
            s = self.s % self.cum[-1]
            xy = np.array([np.interp(s, self.cum, self.contour[:, 0]), np.interp(s, self.cum, self.contour[:, 1])])
            xy = xy + self.noise.tremor()
            self.press = float(np.clip(self.press + self.rng.normal(0, 0.0001), 0.0022, 0.0042))
            target = np.array([xy[0], xy[1], CANVAS_TOP - self.press])
            if self.s >= end:
                self.phase = "lift"
        else:  # lift straight up
            target = np.array([p[0], p[1], CANVAS_TOP + 0.04])
            target = self._toward(p, target, 0.06 / self.control_hz)
        self.last = target
        return target.astype(np.float32)
