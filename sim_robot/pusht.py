"""Push-T (Diffusion Policy's benchmark) on gym-pusht's own environment, and the DP-AG paper's Dynamic Push-T.

`PushTTask` drives `gym_pusht.envs.PushTEnv` unchanged (pymunk physics, PD-controlled agent, 10 Hz control,
100 Hz physics, coverage reward) behind the API every sim_robot task has, so the server's clients, the
collector and the runner treat it as any other task:

  observation, images=False ("kp"): environment_state (16,) the T's 8 keypoints x, y (gym-pusht's
      `environment_state_agent_pos`, LeRobot's pusht_keypoints), agent_pos (2,) the end effector
  observation, images=True ("img"): pixels (96, 96, 3) uint8, agent_pos (2,)
  action (2,): the end effector's target position (the workspace is [0, 512]^2), passed to gym-pusht as it is
  time limit: 300 steps (30 s), gym-pusht's registration and Diffusion Policy's runner; the episode ends when
      coverage first exceeds 0.95 (gym-pusht's `terminated`)

Metrics, as Diffusion Policy's runner and the paper report them: `coverage`, the coverage score, the episode's
maximum of gym-pusht's reward min(coverage / 0.95, 1); `success`, coverage > 0.95 at some step; `avg_jerk` of the
agent's position at the physics rate (100 Hz, env units / s^3) and `time_to_complete`.

`DynamicPushTTask` is the paper's Dynamic Push-T (Appendix, "Dynamic Push-T"): an orange ball travelling at
100 units/s inside the workspace, bouncing off the walls and the end effector and striking the T. It is a
pymunk body added to gym-pusht's space after each reset; its start and heading come from the episode seed.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from . import metrics as M
from .actions import checked_action
from .pusht_space import AGENT_RADIUS, BALL_RADIUS, BALL_SPEED, WORKSPACE, add_ball

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

MAX_STEPS = 300


def _gym_pusht():
    """gym-pusht's env class (imported on first use: pygame, pymunk and shapely load only for Push-T)."""
    from gym_pusht.envs.pusht import PushTEnv

    return PushTEnv


class PushTTask:
    name = "pusht"
    action_dim = 2
    dynamic = False

    def __init__(
        self,
        images: bool = False,
        image_size: int = 96,
        control_hz: float = 10.0,
        time_limit: float | None = None,
    ):
        if control_hz != 10.0:
            raise ValueError(f"{self.name} runs at gym-pusht's 10 Hz control rate, got control_hz={control_hz}")
        self.images = bool(images)
        self.image_size = int(image_size)
        self.control_hz = 10.0
        self.physics_hz = 100.0
        self.time_limit = MAX_STEPS / self.control_hz if time_limit is None else float(time_limit)
        if self.time_limit <= 0:
            raise ValueError(f"time_limit must be positive, got {time_limit}")
        self.env = _gym_pusht()(
            obs_type="pixels_agent_pos" if self.images else "environment_state_agent_pos",
            render_mode="rgb_array",
            observation_width=self.image_size,
            observation_height=self.image_size,
        )
        self._needs_reset = True
        self.seed: int | None = None

    # -- spec ------------------------------------------------------------------------------------
    @property
    def obs_spec(self) -> dict:
        spec = {"agent_pos": {"shape": [2], "dtype": "float32", "image": False}}
        if self.images:
            spec["pixels"] = {"shape": [self.image_size, self.image_size, 3], "dtype": "uint8", "image": True}
        else:
            spec["environment_state"] = {"shape": [16], "dtype": "float32", "image": False}
            if self.dynamic:
                spec["ball"] = {"shape": [2], "dtype": "float32", "image": False}
        return spec

    @property
    def action_low(self) -> np.ndarray:
        return np.zeros(2)

    @property
    def action_high(self) -> np.ndarray:
        return np.full(2, WORKSPACE)

    # -- API ---------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
        self.seed = seed
        raw, _ = self.env.reset(seed=seed, options=options)
        self._after_reset(seed)
        if self.dynamic:  # the ball joined the space after gym-pusht drew its first observation
            raw = self.env.get_obs()
        physics_step = self.env.space.step

        def recorded_step(dt: float) -> None:  # the agent's position at the physics rate, for the jerk metric
            physics_step(dt)
            self._agent_log.append(tuple(self.env.agent.position))

        self.env.space.step = recorded_step
        self._agent_log: list[tuple[float, float]] = [tuple(self.env.agent.position)]
        self.steps = 0
        self.best_score = 0.0
        self._success_time: float | None = None
        self._needs_reset = False
        return self._obs(raw), {"success": False, "time": 0.0}

    def _after_reset(self, seed: int | None) -> None:
        """Task additions to gym-pusht's freshly built space (Dynamic Push-T's ball)."""

    def step(self, action: ArrayLike) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError(f"{self.name}: call reset() before step() (and after an episode ends)")
        a = checked_action(self.name, action, self.action_dim)
        raw, reward, terminated, _, info = self.env.step(a)  # as gym-pusht takes it: no clipping of ours
        self.steps += 1
        self.best_score = max(self.best_score, float(reward))
        t = self.steps / self.control_hz
        if terminated and self._success_time is None:
            self._success_time = t
        truncated = not terminated and t >= self.time_limit - 1e-9
        out = {"success": bool(terminated), "time": t, "coverage": float(info["coverage"])}
        if terminated or truncated:
            out["metrics"] = self.episode_metrics()
            self._needs_reset = True
        return self._obs(raw), float(reward), bool(terminated), truncated, out

    def episode_metrics(self) -> dict:
        return M.episode_metrics(
            np.array(self._agent_log),
            1.0 / self.physics_hz,
            self._success_time is not None,
            self._success_time,
            self.steps / self.control_hz,
            coverage=self.best_score,
        )

    @property
    def ee_log(self) -> np.ndarray:
        return np.array(self._agent_log)

    def _obs(self, raw: dict) -> dict[str, np.ndarray]:
        """gym-pusht's observation (drawn once a step, by its own step) in this task's keys and dtypes."""
        obs = {"agent_pos": np.asarray(raw["agent_pos"], dtype=np.float32)}
        if self.images:
            obs["pixels"] = np.ascontiguousarray(raw["pixels"], dtype=np.uint8)
        else:
            obs["environment_state"] = np.asarray(raw["environment_state"], dtype=np.float32)
        return obs

    def render(self, camera: str = "scene", size: tuple[int, int] | None = None) -> np.ndarray:
        """RGB uint8 of the whole workspace (the last action marked), (height, width) = size (default 240 x 240); the
        square workspace is centred on a white frame of that size, not stretched."""
        import cv2

        h, w = size if size is not None else (240, 240)
        side = min(h, w)
        square = cv2.resize(self.env.render(), (side, side), interpolation=cv2.INTER_AREA)
        frame = np.full((h, w, 3), 255, np.uint8)
        top, left = (h - side) // 2, (w - side) // 2
        frame[top : top + side, left : left + side] = square
        return frame

    def make_expert(self, seed: int | None = None) -> Any:
        from .pusht_expert import PushTExpert

        return PushTExpert(self, seed)

    def close(self) -> None:
        self.env.close()


class DynamicPushTTask(PushTTask):
    name = "dynamic_pusht"
    dynamic = True

    def _after_reset(self, seed: int | None) -> None:
        rng = np.random.default_rng(None if seed is None else [int(seed), 0xBA11])
        start = ball_start(rng, self.env)
        heading = rng.uniform(-math.pi, math.pi)
        velocity = (BALL_SPEED * math.cos(heading), BALL_SPEED * math.sin(heading))
        self.ball = add_ball(self.env.space, tuple(start), velocity)

    def _obs(self, raw: dict) -> dict[str, np.ndarray]:
        obs = super()._obs(raw)
        if not self.images:
            obs["ball"] = np.asarray(self.ball.position, dtype=np.float32)
        return obs


def ball_start(rng: np.random.Generator, env: Any) -> np.ndarray:
    """A start inside the walls, clear of the agent and the T (rejection sampling on the episode's stream)."""
    from gym_pusht.envs.pusht import pymunk_to_shapely
    from shapely.geometry import Point

    block = pymunk_to_shapely(env.block, env.block.shapes)
    agent = np.array(env.agent.position)
    for _ in range(1000):
        p = rng.uniform(40.0, WORKSPACE - 40.0, 2)
        if np.linalg.norm(p - agent) > AGENT_RADIUS + BALL_RADIUS + 30 and block.distance(Point(p)) > BALL_RADIUS + 20:
            return p
    raise RuntimeError("no free start for the ball")  # pragma: no cover - the workspace is mostly free
