"""The action check every task's step makes before acting."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def checked_action(task: str, action: ArrayLike, dim: int) -> np.ndarray:
    """``action`` as float64 of shape (dim,); ValueError naming the task for a wrong shape or a non-finite value."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (dim,):
        raise ValueError(f"{task}: action must have shape ({dim},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{task}: action has non-finite values: {a}")
    return a
