"""DDPM noise schedule and the DDPM / DDIM / distilled students' samplers in torch.

The numpy twin in `server/sampler.py` runs the same arithmetic on onnxruntime outputs; export checks that the
two agree. Conventions (diffusers' DDPMScheduler with fixed_small variance, DDIMScheduler with eta = 0,
set_alpha_to_one and "leading" spacing, epsilon prediction, x0 clipped to [-clip, clip]; the distilled
students' samplers) are written out in `server/sampler.py`'s docstring, which also owns the noise rows a
request needs (`server.sampler.n_noise`) and the students' grids (`Consistency`, `Progressive`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from server.sampler import Consistency, Student, n_noise


def squaredcos_cap_v2(num_train_timesteps: int, max_beta: float = 0.999) -> np.ndarray:
    """Betas of the cosine schedule (Nichol & Dhariwal 2021), float64."""

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    k = num_train_timesteps
    return np.array([min(1 - alpha_bar((i + 1) / k) / alpha_bar(i / k), max_beta) for i in range(k)], dtype=np.float64)


def alphas_cumprod(num_train_timesteps: int, beta_schedule: str = "squaredcos_cap_v2") -> np.ndarray:
    if beta_schedule != "squaredcos_cap_v2":
        raise ValueError(f"unsupported beta_schedule {beta_schedule!r}; only 'squaredcos_cap_v2'")
    return np.cumprod(1.0 - squaredcos_cap_v2(num_train_timesteps))


def add_noise(x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor, ac: torch.Tensor) -> torch.Tensor:
    """q(x_t | x_0): sqrt(a_t) x0 + sqrt(1 - a_t) eps, with `ac` the alphas_cumprod tensor."""
    a = ac[t].view(-1, *([1] * (x0.dim() - 1)))
    return a.sqrt() * x0 + (1 - a).sqrt() * noise


def _sqrt(v: float | torch.Tensor) -> float | torch.Tensor:
    return v.sqrt() if isinstance(v, torch.Tensor) else math.sqrt(v)


def ddim_step(
    x: torch.Tensor, eps: torch.Tensor, a_t: float | torch.Tensor, a_prev: float | torch.Tensor, clip: float | None
) -> torch.Tensor:
    """One DDIM step (eta 0) from alpha-bar ``a_t`` to ``a_prev``, x0 clipped to [-clip, clip] (None: unclipped,
    as a progressive student steps); the alphas are floats (the sampler) or per-row tensors broadcast against
    ``x`` (distillation's teacher step)."""
    x0 = (x - _sqrt(1 - a_t) * eps) / _sqrt(a_t)
    if clip is None:
        return _sqrt(a_prev) * x0 + _sqrt(1 - a_prev) * eps
    x0 = x0.clamp(-clip, clip)
    eps = (x - _sqrt(a_t) * x0) / _sqrt(1 - a_t)
    return _sqrt(a_prev) * x0 + _sqrt(1 - a_prev) * eps


def consistency_function(
    x: torch.Tensor, eps: torch.Tensor, t: torch.Tensor, ac: torch.Tensor, consistency: Consistency
) -> torch.Tensor:
    """f(x_t, t) = c_skip(t) x_t + c_out(t) x0(x_t, eps) per batch row (`server.sampler.Consistency.scalings`);
    unclipped, as distillation trains it."""
    shape = (-1, *([1] * (x.dim() - 1)))
    a = ac[t].view(shape).to(x.dtype)
    scalings = torch.tensor([consistency.scalings(int(i)) for i in t.tolist()], dtype=x.dtype, device=x.device)
    c_skip, c_out = scalings[:, 0].view(shape), scalings[:, 1].view(shape)
    return c_skip * x + c_out * (x - (1 - a).sqrt() * eps) / a.sqrt()


def sample(
    denoise: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    noise: torch.Tensor,
    num_steps: int,
    ac: np.ndarray,
    clip: float = 1.0,
    known: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    student: Student | None = None,
) -> torch.Tensor:
    """Run the reverse process. `denoise(x, t_batch) -> eps`; `noise` is (B, n_noise, H, A) (see `n_noise`);
    `student`: a distilled student's sampling, as `server.sampler.sample` runs it.

    `known` (B, H, A) and `mask` (B, H, 1) bool inpaint rows as `server.sampler.sample` does: before every
    network call the masked rows of x_t are `known` noised to that step's level with the request's x_T noise,
    and after the last step `known` itself."""
    k = len(ac)
    x_t_noise = noise[:, 0]

    def impose(v: torch.Tensor, a_t: float) -> torch.Tensor:
        if mask is None:
            return v
        level = known if a_t >= 1.0 else math.sqrt(a_t) * known + math.sqrt(1 - a_t) * x_t_noise
        return torch.where(mask, level, v)

    rows = n_noise(num_steps, k, student)
    if noise.shape[1] != rows:
        raise ValueError(f"noise has {noise.shape[1]} rows, {rows} needed for {num_steps} steps")
    x = noise[:, 0]
    b = x.shape[0]
    if isinstance(student, Consistency):
        visited = student.visited(num_steps)
        for i, t in enumerate(visited):
            x = impose(x, float(ac[t]))
            eps = denoise(x, torch.full((b,), t, dtype=torch.long, device=x.device))
            a_t = float(ac[t])
            c_skip, c_out = student.scalings(t)
            x0 = (c_skip * x + c_out * ((x - math.sqrt(1 - a_t) * eps) / math.sqrt(a_t))).clamp(-clip, clip)
            if i + 1 < len(visited):
                a_next = float(ac[visited[i + 1]])
                x = math.sqrt(a_next) * x0 + math.sqrt(1 - a_next) * noise[:, i + 1]
            else:
                x = x0
        return impose(x, 1.0)
    if student is not None:
        visited = student.visited(num_steps)
        for i, t in enumerate(visited):
            x = impose(x, float(ac[t]))
            eps = denoise(x, torch.full((b,), t, dtype=torch.long, device=x.device))
            a_next = float(ac[visited[i + 1]]) if i + 1 < len(visited) else 1.0
            x = ddim_step(x, eps, float(ac[t]), a_next, None)
        return impose(x.clamp(-clip, clip), 1.0)
    if num_steps == k:
        for t in range(k - 1, -1, -1):
            x = impose(x, float(ac[t]))
            eps = denoise(x, torch.full((b,), t, dtype=torch.long, device=x.device))
            a_t, a_prev = float(ac[t]), float(ac[t - 1]) if t > 0 else 1.0
            b_t, b_prev = 1 - a_t, 1 - a_prev
            cur_a = a_t / a_prev
            cur_b = 1 - cur_a
            x0 = ((x - math.sqrt(b_t) * eps) / math.sqrt(a_t)).clamp(-clip, clip)
            x = (math.sqrt(a_prev) * cur_b / b_t) * x0 + (math.sqrt(cur_a) * b_prev / b_t) * x
            if t > 0:
                x = x + math.sqrt(max(b_prev / b_t * cur_b, 1e-20)) * noise[:, k - t]
        return impose(x, 1.0)
    step = k // num_steps
    for t in range(step * (num_steps - 1), -1, -step):
        x = impose(x, float(ac[t]))
        eps = denoise(x, torch.full((b,), t, dtype=torch.long, device=x.device))
        a_t = float(ac[t])
        a_prev = float(ac[t - step]) if t - step >= 0 else 1.0
        x = ddim_step(x, eps, a_t, a_prev, clip)
    return impose(x, 1.0)
