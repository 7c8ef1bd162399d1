"""Numpy diffusion sampler: the noise schedule, per-seed noise, and DDPM / DDIM / distilled students' sampling.

Exactly the sampler contract of the team conventions (the torch twin in training/ must agree to ~1e-6):
coefficients are float64 python floats (``math``, never ``np.float64``, so that float32 arrays stay
float32 under NEP 50), arrays are float32, and the timestep is fed to the network as int64.

Noise for one request with seed ``s``: ``rng = np.random.default_rng(s)``; row 0 is ``x_T``; for DDPM
rows ``1..K-1`` are ``z_{K-1} .. z_1`` in that order; for a consistency student's n-step sampling rows
``1..n-1`` re-noise its estimate before steps 2..n. So a request's answer depends on its seed only, never on
which batch it was computed in.

Two kinds of distilled student (``training.distill``) predict eps with the teacher's network:

- a consistency student (:class:`Consistency`): its consistency function is f(x_t, t) = c_skip(t) x_t +
  c_out(t) x0(x_t, eps), with x0 the usual estimate and LCM's boundary scalings (``c_skip(0) = 1``,
  ``c_out(0) = 0``, so f(x, 0) = x);
- a progressively distilled student (:class:`Progressive`): DDIM at its own timesteps, each step fitted to
  several of its teacher's.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

EpsFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""eps_fn(sample float32 (B, H, A), timestep int64 (B,)) -> eps float32 (B, H, A)"""


def alphas_cumprod(num_train_timesteps: int) -> np.ndarray:
    """squaredcos_cap_v2 cumulative alphas, float64, shape (K,)."""
    k = int(num_train_timesteps)
    if k < 1:
        raise ValueError(f"num_train_timesteps must be >= 1, got {num_train_timesteps}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = np.array([min(1 - alpha_bar((i + 1) / k) / alpha_bar(i / k), 0.999) for i in range(k)], dtype=np.float64)
    return np.cumprod(1.0 - betas)


def spread(grid: tuple[int, ...], num_steps: int) -> list[int]:
    """The timesteps of an ascending ``grid`` that an n-step sampling visits, first to last: n of them spread
    from the top down (4 of 0, 6, ..., 90: 90, 66, 42, 18)."""
    n = len(grid)
    return [grid[n - 1 - (i * n) // int(num_steps)] for i in range(int(num_steps))]


def _check_grid(grid: tuple[int, ...], what: str) -> None:
    if not grid or grid[0] < 0 or any(b <= a for a, b in zip(grid, grid[1:])):
        raise ValueError(f"{what} timesteps must be ascending non-negative integers, got {list(grid)}")


@dataclass(frozen=True)
class Consistency:
    """How a consistency-distilled student samples (model.json's scheduler of type "consistency").

    ``timesteps``: the ascending grid it was distilled on (the teacher's DDIM grid; its first is 0), so at
    most ``len(timesteps)`` steps. ``sigma_data`` and ``timestep_scaling``: the boundary scalings' constants."""

    timesteps: tuple[int, ...]
    sigma_data: float = 0.5
    timestep_scaling: float = 10.0

    def __post_init__(self) -> None:
        _check_grid(self.timesteps, "consistency")
        if self.timesteps[0] != 0:
            raise ValueError(f"consistency timesteps must start at 0, got {list(self.timesteps)}")
        if not (self.sigma_data > 0 and self.timestep_scaling > 0):
            raise ValueError("consistency sigma_data and timestep_scaling must be positive")

    def scalings(self, t: int) -> tuple[float, float]:
        """(c_skip, c_out) at timestep ``t``: c_skip = s^2 / ((k t)^2 + s^2), c_out = k t / sqrt((k t)^2 + s^2)."""
        kt = self.timestep_scaling * t
        d = kt * kt + self.sigma_data**2
        return self.sigma_data**2 / d, kt / math.sqrt(d)

    def visited(self, num_steps: int) -> list[int]:
        return spread(self.timesteps, num_steps)


@dataclass(frozen=True)
class Progressive:
    """How a progressively distilled student samples (model.json's scheduler of type "progressive"; Salimans &
    Ho, "Progressive Distillation for Fast Sampling of Diffusion Models", ICLR 2022).

    ``timesteps``: ascending; it samples DDIM (eta 0) from each to the one below and from the lowest to the
    clean chunk, each step fitted to several of its teacher's. Its x0 estimates are left unclipped until the
    answer, which is clipped: the steps were fitted unclipped, and clipping one would move it off the teacher's
    path. At most ``len(timesteps)`` steps; fewer visit a spread of them, as a consistency student's do."""

    timesteps: tuple[int, ...]

    def __post_init__(self) -> None:
        _check_grid(self.timesteps, "progressive")

    def visited(self, num_steps: int) -> list[int]:
        return spread(self.timesteps, num_steps)


Student = Consistency | Progressive
"""A distilled student's sampler; None where a policy samples with DDPM / DDIM."""


def is_ddpm(num_steps: int, num_train_timesteps: int) -> bool:
    return int(num_steps) == int(num_train_timesteps)


def max_steps(num_train_timesteps: int, student: Student | None = None) -> int:
    """The most steps a scheduler samples with: K (DDPM), or a student's grid size."""
    return len(student.timesteps) if student is not None else int(num_train_timesteps)


def n_noise(num_steps: int, num_train_timesteps: int, student: Student | None = None) -> int:
    """Rows of noise one request needs: K for DDPM (x_T and z_{K-1}..z_1), 1 for DDIM and a progressive student
    (x_T), n for an n-step consistency sampling (x_T and a re-noising draw before each later step)."""
    check_steps(num_steps, num_train_timesteps, student)
    if isinstance(student, Consistency):
        return int(num_steps)
    if student is not None:
        return 1
    return int(num_train_timesteps) if is_ddpm(num_steps, num_train_timesteps) else 1


def check_steps(num_steps: int, num_train_timesteps: int, student: Student | None = None) -> None:
    if isinstance(num_steps, bool) or not isinstance(num_steps, (int, np.integer)):
        raise ValueError(f"num_steps must be an integer, got {type(num_steps).__name__}")
    most = max_steps(num_train_timesteps, student)
    if not 1 <= int(num_steps) <= most:
        raise ValueError(f"num_steps must be in [1, {most}], got {num_steps}")


def draw_noise(
    seed: int,
    horizon: int,
    action_dim: int,
    num_steps: int,
    num_train_timesteps: int,
    student: Student | None = None,
) -> np.ndarray:
    """The noise of one request: float32 (n_noise, horizon, action_dim), reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    rows = n_noise(num_steps, num_train_timesteps, student)
    out = np.empty((rows, horizon, action_dim), dtype=np.float32)
    for j in range(rows):
        out[j] = rng.standard_normal((horizon, action_dim), dtype=np.float32)
    return out


def timesteps(num_steps: int, num_train_timesteps: int, student: Student | None = None) -> list[int]:
    """The timesteps visited, first to last."""
    check_steps(num_steps, num_train_timesteps, student)
    if student is not None:
        return student.visited(num_steps)
    k = int(num_train_timesteps)
    if is_ddpm(num_steps, k):
        return list(range(k - 1, -1, -1))
    step = k // int(num_steps)
    return [i * step for i in range(int(num_steps))][::-1]


def inpaint(x: np.ndarray, known: np.ndarray, mask: np.ndarray, x_t_noise: np.ndarray, a_t: float) -> np.ndarray:
    """x_t with its known rows replaced by the known values forward-noised to level ``a_t`` (alpha-bar), using
    the request's own x_T noise, so that the result is reproducible from the seed (``a_t = 1``: the values)."""
    level = known if a_t >= 1.0 else math.sqrt(a_t) * known + math.sqrt(1.0 - a_t) * x_t_noise
    return np.where(mask, level, x).astype(np.float32, copy=False)


def sample(
    eps_fn: EpsFn,
    noise: np.ndarray,
    num_steps: int,
    ac: np.ndarray,
    clip_sample: bool = True,
    clip_range: float = 1.0,
    known: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    student: Student | None = None,
) -> np.ndarray:
    """Run the reverse process; ``noise`` is float32 (B, n_noise, H, A); returns normalised x_0 float32 (B, H, A).

    ``ac`` is :func:`alphas_cumprod` of the scheduler; ``num_steps == len(ac)`` is DDPM, fewer is DDIM (eta 0).
    With a :class:`Consistency` ``student``, multistep consistency sampling: at each visited timestep
    x_0 = f(x_t, t) (clipped), then x_0 forward-noised to the next visited timestep with the next noise row.
    With a :class:`Progressive` one, DDIM from each visited timestep to the next, x_0 clipped at the end only.
    Inpainting (real-time chunking): ``known`` float32 (B, H, A) normalised values and ``mask`` bool (B, H, 1)
    the rows they fix. Before every network call the masked rows of x_t are replaced by ``known`` noised to
    that step's level (:func:`inpaint`), and after the last step by ``known`` itself. An all-False mask gives
    the plain chunk bit for bit.
    """
    k = len(ac)
    check_steps(num_steps, k, student)
    noise = np.asarray(noise, dtype=np.float32)
    want = n_noise(num_steps, k, student)
    if noise.ndim != 4 or noise.shape[1] != want:
        raise ValueError(f"noise must be (B, {want}, horizon, action_dim) for num_steps={num_steps}, got {noise.shape}")
    b = noise.shape[0]
    x: np.ndarray = noise[:, 0].copy()
    lo, hi = -float(clip_range), float(clip_range)

    def clip(v: np.ndarray) -> np.ndarray:
        return np.clip(v, lo, hi) if clip_sample else v

    if (known is None) != (mask is None):
        raise ValueError("known and mask go together")
    x_t_noise = noise[:, 0]

    def impose(v: np.ndarray, a_t: float) -> np.ndarray:
        return v if mask is None or known is None else inpaint(v, known, mask, x_t_noise, a_t)

    if isinstance(student, Consistency):
        visited = student.visited(num_steps)
        for i, t in enumerate(visited):
            x = impose(x, float(ac[t]))
            eps: np.ndarray = np.asarray(eps_fn(x, np.full((b,), t, dtype=np.int64)), dtype=np.float32)
            a_t = float(ac[t])
            c_skip, c_out = student.scalings(t)
            x0 = clip(c_skip * x + c_out * ((x - math.sqrt(1.0 - a_t) * eps) / math.sqrt(a_t)))
            if i + 1 < len(visited):
                a_next = float(ac[visited[i + 1]])
                x = math.sqrt(a_next) * x0 + math.sqrt(1.0 - a_next) * noise[:, i + 1]
            else:
                x = x0
    elif student is not None:
        visited = student.visited(num_steps)
        for i, t in enumerate(visited):
            x = impose(x, float(ac[t]))
            eps = np.asarray(eps_fn(x, np.full((b,), t, dtype=np.int64)), dtype=np.float32)
            a_t = float(ac[t])
            a_next = float(ac[visited[i + 1]]) if i + 1 < len(visited) else 1.0
            x0 = (x - math.sqrt(1.0 - a_t) * eps) / math.sqrt(a_t)
            x = math.sqrt(a_next) * x0 + math.sqrt(1.0 - a_next) * eps
        x = clip(x)
    elif is_ddpm(num_steps, k):
        for t in range(k - 1, -1, -1):
            x = impose(x, float(ac[t]))
            eps = np.asarray(eps_fn(x, np.full((b,), t, dtype=np.int64)), dtype=np.float32)
            a_t = float(ac[t])
            a_prev = float(ac[t - 1]) if t > 0 else 1.0
            b_t = 1.0 - a_t
            b_prev = 1.0 - a_prev
            cur_a = a_t / a_prev
            cur_b = 1.0 - cur_a
            x0 = clip((x - math.sqrt(b_t) * eps) / math.sqrt(a_t))
            mean = (math.sqrt(a_prev) * cur_b / b_t) * x0 + (math.sqrt(cur_a) * b_prev / b_t) * x
            if t > 0:
                x = mean + math.sqrt(max(b_prev / b_t * cur_b, 1e-20)) * noise[:, k - t]
            else:
                x = mean
    else:
        step = k // int(num_steps)
        for t in timesteps(num_steps, k):
            x = impose(x, float(ac[t]))
            eps = np.asarray(eps_fn(x, np.full((b,), t, dtype=np.int64)), dtype=np.float32)
            prev = t - step
            a_t = float(ac[t])
            a_prev = float(ac[prev]) if prev >= 0 else 1.0
            x0 = clip((x - math.sqrt(1.0 - a_t) * eps) / math.sqrt(a_t))
            eps = (x - math.sqrt(a_t) * x0) / math.sqrt(1.0 - a_t)
            x = math.sqrt(a_prev) * x0 + math.sqrt(1.0 - a_prev) * eps
    return impose(x, 1.0).astype(np.float32, copy=False)
