"""The robot-facing contract shared by every loop, client and the server (DESIGN.md §4).

Chunk rows. A predicted chunk has ``horizon`` rows; row ``n_obs_steps - 1`` is the action for the newest
observation (Diffusion Policy's convention: training windows start ``n_obs_steps - 1`` ticks before it).
A controller executes rows ``n_obs_steps - 1 ... n_obs_steps - 2 + n_action_steps``, shifted by the ticks
that passed since the observation. :func:`executed_rows` is that rule; the synchronous evaluation loop
(``sim_robot.rollout.run_episode``) and the wall-clock ``ActionChunker`` both call it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["DEFAULT_ZENOH_ENDPOINT", "DEFAULT_ZENOH_PREFIX", "executed_rows"]

#: Zenoh key-expression prefix of every key (DESIGN.md §6) and the server's built-in loopback endpoint
DEFAULT_ZENOH_PREFIX = "dpag"
DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"


def executed_rows(actions: np.ndarray, n_obs_steps: int, n_action_steps: int) -> np.ndarray:
    """The ``n_action_steps`` rows of a ``(horizon, action_dim)`` chunk that run, oldest first.

    Raises ValueError when the chunk is too short to hold them.
    """
    a = np.asarray(actions)
    first = n_obs_steps - 1
    if n_obs_steps < 1 or n_action_steps < 1:
        raise ValueError(f"n_obs_steps and n_action_steps must be >= 1, got {n_obs_steps}, {n_action_steps}")
    if a.ndim != 2 or a.shape[0] < first + n_action_steps:
        raise ValueError(f"a chunk of shape {a.shape} cannot hold rows {first}..{first + n_action_steps - 1} "
                         f"(n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps})")
    return a[first:first + n_action_steps]
