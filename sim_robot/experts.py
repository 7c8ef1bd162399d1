"""What the scripted experts share: a demonstrator's imperfections.

Each task's expert (in the task's module) is a feedback controller that sees only the task's
observation (no privileged simulator state), plus this noise model so demonstrations look like a
human's: a per-episode speed, a slow speed drift, hand tremor (AR(1), a few mm), and occasional
hesitations (the hand stops for a few ticks). Corrections come from the feedback itself: a push that
slips, a drifted stroke or a peg that lands on the rim is fixed by the next actions.
"""

from __future__ import annotations

import numpy as np


class HumanNoise:
    def __init__(
        self,
        rng: np.random.Generator,
        dim: int,
        tremor_std: float = 0.0015,
        tremor_rho: float = 0.8,
        speed_range: tuple[float, float] = (0.8, 1.2),
        hesitate_prob: float = 0.015,
        hesitate_ticks: tuple[int, int] = (2, 6),
    ):
        self.rng = rng
        self.dim = dim
        self.tremor_std = tremor_std
        self.rho = tremor_rho
        self.base_speed = float(rng.uniform(*speed_range))
        self.drift = 0.0
        self.hesitate_prob = hesitate_prob
        self.hesitate_ticks = hesitate_ticks
        self._tremor = np.zeros(dim)
        self._hold = 0

    @property
    def speed(self) -> float:
        """Current speed factor (per-episode base times a slow drift)."""
        self.drift = float(np.clip(0.95 * self.drift + 0.05 * self.rng.normal(0.0, 0.3), -0.3, 0.3))
        return self.base_speed * (1.0 + self.drift)

    def tremor(self) -> np.ndarray:
        innov = self.rng.normal(0.0, self.tremor_std * np.sqrt(1 - self.rho**2), self.dim)
        self._tremor = self.rho * self._tremor + innov
        return self._tremor.copy()

    def hesitating(self) -> bool:
        """True while the demonstrator pauses (the expert then holds its last target)."""
        if self._hold > 0:
            self._hold -= 1
            return True
        if self.rng.random() < self.hesitate_prob:
            self._hold = int(self.rng.integers(*self.hesitate_ticks))
            return True
        return False


def expert_rng(seed: int | None) -> np.random.Generator:
    """The expert's own random stream for an episode seed (independent of the env's stream)."""
    return np.random.default_rng(None if seed is None else [int(seed), 0x5EED])
