"""Simulated UR5 (MuJoCo) with the DP-AG paper's real-robot tasks, their scripted experts and metrics.

import sim_robot
env = sim_robot.make("candy_push", images=False)
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_low)   # info["metrics"] at the end
"""

from __future__ import annotations

from typing import Any

from .base import UR5Env
from .candy_push import CandyPushDynamicEnv, CandyPushEnv
from .painting import PaintingEnv
from .peg_in_hole import PegInHoleEnv
from .pusht import DynamicPushTTask, PushTTask

TASKS: dict[str, type[UR5Env] | type[PushTTask]] = {
    "painting": PaintingEnv,
    "candy_push": CandyPushEnv,
    "candy_push_dynamic": CandyPushDynamicEnv,
    "peg_in_hole": PegInHoleEnv,
    "pusht": PushTTask,
    "dynamic_pusht": DynamicPushTTask,
}


def make(task: str, images: bool = False, **kwargs: Any) -> UR5Env | PushTTask:
    """Build a task env by name: images, image_size, control_hz, physics_hz, record_hz, time_limit."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; available: {sorted(TASKS)}")
    return TASKS[task](images=images, **kwargs)


__all__ = ["TASKS", "UR5Env", "make"]
