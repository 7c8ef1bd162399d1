"""Synthetic datasets for tests and benchmarks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

#: the observation spec of :func:`write_reaching_zarr`'s buffers
REACHING_SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "goal": {"shape": [2], "dtype": "float32", "image": False},
}


def write_reaching_zarr(path: Path, n_episodes: int = 8, length: int = 40, seed: int = 0) -> Path:
    """A 2-D point that moves to a goal; obs agent_pos (2,), goal (2,); action = next position target."""
    rng = np.random.default_rng(seed)
    pos_all, goal_all, act_all, ends = [], [], [], []
    for _ in range(n_episodes):
        pos, goal = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        for _ in range(length):
            target = pos + 0.15 * (goal - pos)
            pos_all.append(pos.copy()), goal_all.append(goal.copy()), act_all.append(target)
            pos = target
        ends.append(len(act_all))
    root = zarr.open(str(path), mode="w")
    root["data/agent_pos"] = np.asarray(pos_all, np.float32)
    root["data/goal"] = np.asarray(goal_all, np.float32)
    root["data/action"] = np.asarray(act_all, np.float32)
    root["meta/episode_ends"] = np.asarray(ends, np.int64)
    return path
