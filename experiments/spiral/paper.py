"""The irregular-spiral experiment to the paper's protocol (Section 6.1): Base Flow vs VJP-Guided Flow.

Run:  python -m experiments.spiral [--protocol paper] [--seeds 3] [--epochs 100] [--out DIR]

Data: the spiral generator of Chen et al. 2018 (latent ODE), with a per-spiral speed and noise level.
  A dense grid of 1,000 angles theta over [0, 6 pi]. Counter-clockwise: r = 0.3 theta, centred at (+5, 0).
  Clockwise: r = 0.3 * 50 / (6 pi + 1 - theta), centred at (-5, 0) (half the spirals each, shuffled).
  Each spiral takes a random window of 200 consecutive grid points and, inside it, 100 sorted random points:
  irregular times. Its clock runs at a speed ~ U[0.5, 1.5], so the time of a point is
  (theta - theta_window_start) / speed. Its noise is sigma ~ U[0.02, 0.1] (times N(0, I)), added to the
  positions.
  Scale: positions are in the generator's units. The clockwise spirals reach radius 15, so before training
  every coordinate is standardised with the training set's mean and std. The reported MSEs are in those
  standardised units; results.json also has them in the generator's units. Times are in units of the
  training set's mean gap.

Task: the encoder reads the first 50 noisy points. The model reconstructs them and extrapolates the other 50
  (times known). The MSE is reported against the noisy and the clean targets, for reconstruction,
  extrapolation and all 100 points, over 200 held-out spirals.

Models (the same encoder, head and drift for both, with the same initialisation for a given seed):
  encoder: LSTM(128, 2 layers) over (x, dt) of the observed half, read backwards, gives the latent z at the
    first time;
  Base Flow: z <- z + mu(z) dt between query times (Euler); y = head(z);
  VJP-Guided Flow: the paper's SDE by Euler-Maruyama,
      z <- z + [mu(z) + gamma J^T y(z)] dt + sigma(z) sqrt(dt) xi,  J = d head / d z,  J^T y by one VJP,
    with xi ~ N(0, I) in training and xi = 0 at evaluation. The loss is the MSE only, as Section 6.1 names:
    there is no KL term. sigma(z) is a learned constant per latent dimension by default
    (``diffusion="constant"``); ``"state"``, softplus(Linear(z)), feeds back on itself: the noise it adds grows
    the latent, which grows sigma, and from initialisation on the training latents run to norms of 1e5 and
    more, so the head learns to ignore them and the flow predicts the mean trajectory.
  Training: Adam 1e-3, batch 32, 100 epochs, MSE on all 100 noisy points, the gradient's norm clipped to 1 for
    both models (0 turns it off). The 99 unrolled steps, with the VJP's second-order graph, otherwise blow the
    loss up in spikes from which the VJP flow ends predicting the mean trajectory.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np
import torch
from torch import nn

from experiments.spiral import DEFAULT_SCHEDULE, SpiralRun
from experiments.spiral.next_step import observed, vjp_term
from training.evaluate.stats import mean_std
from training.outputs import write_csv_rows

HIDDEN, LAYERS = 128, 2
N_DENSE, WINDOW, N_POINTS = 1000, 200, 100
SPEED_RANGE = (0.5, 1.5)
SIGMA_RANGE = (0.02, 0.1)
# the VJP flow's diffusion sigma(z): "constant", a learned log-variance per latent dimension (initial sigma
# exp(-2) = 0.135); "state", softplus(Linear(z)), which grows with the latent it drives and diverges
DIFFUSIONS = ("constant", "state")
CONSTANT_LOGVAR_INIT = -4.0


def chen_spirals(n_spirals: int = 1000, seed: int = 0) -> dict[str, np.ndarray]:
    """``t`` (N, 100) float32 increasing from 0, ``clean`` and ``obs`` (N, 100, 2), ``sigma`` (N,), ``cw`` (N,)."""
    if n_spirals < 2 or n_spirals % 2:
        raise ValueError(f"n_spirals must be an even number >= 2, got {n_spirals}")
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.0, 6 * math.pi, N_DENSE)
    r_cc = 0.3 * theta
    ccw = np.stack([r_cc * np.cos(theta) + 5.0, r_cc * np.sin(theta)], -1)
    z_cw = 6 * math.pi + 1.0 - theta
    r_cw = 0.3 * 50.0 / z_cw
    cw_traj = np.stack([r_cw * np.cos(z_cw) - 5.0, r_cw * np.sin(z_cw)], -1)
    cw = rng.permutation(np.repeat([False, True], n_spirals // 2))
    t, clean = np.empty((n_spirals, N_POINTS)), np.empty((n_spirals, N_POINTS, 2))
    speed = rng.uniform(*SPEED_RANGE, n_spirals)
    sigma = rng.uniform(*SIGMA_RANGE, n_spirals)
    for i in range(n_spirals):
        start = rng.integers(0, N_DENSE - WINDOW + 1)
        idx = start + np.sort(rng.choice(WINDOW, N_POINTS, replace=False))
        clean[i] = (cw_traj if cw[i] else ccw)[idx]
        t[i] = (theta[idx] - theta[idx[0]]) / speed[i]
    return observed(t, clean, sigma, rng, cw=cw)


class Flow(nn.Module):
    """Encoder + latent flow + head. ``vjp=False`` is the Base Flow, ``vjp=True`` the VJP-Guided Flow."""

    def __init__(self, vjp: bool, gamma: float = 1.0, diffusion: str = "constant"):
        super().__init__()
        if diffusion not in DIFFUSIONS:
            raise ValueError(f"diffusion must be one of {DIFFUSIONS}, got {diffusion!r}")
        self.encoder = nn.LSTM(3, HIDDEN, num_layers=LAYERS, batch_first=True)
        self.mu = nn.Sequential(nn.Linear(HIDDEN, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN))
        self.head = nn.Sequential(nn.Linear(HIDDEN, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, 2))
        self.log_sigma = nn.Linear(HIDDEN, HIDDEN) if vjp and diffusion == "state" else None
        self.diffusion_logvar = (
            nn.Parameter(torch.full((HIDDEN,), CONSTANT_LOGVAR_INIT)) if vjp and diffusion == "constant" else None
        )
        self.vjp, self.gamma, self.diffusion = vjp, gamma, diffusion

    def sigma(self, z: torch.Tensor) -> torch.Tensor:
        """The SDE's diffusion sigma(z), one value per latent dimension."""
        if self.diffusion == "state":
            return nn.functional.softplus(self.log_sigma(z))
        return torch.exp(0.5 * self.diffusion_logvar).expand_as(z)

    def forward(self, x_obs: torch.Tensor, dt_obs: torch.Tensor, dt_query: torch.Tensor) -> torch.Tensor:
        """x_obs (B, P/2, 2) and its gaps dt_obs (B, P/2) (dt_obs[:, 0] = 0); dt_query (B, P - 1): gaps between
        the P query times. Returns y (B, P, 2) at every query time."""
        enc_in = torch.cat([x_obs, dt_obs[..., None]], -1).flip(1)  # read backwards: z is the first time's
        z = self.encoder(enc_in)[0][:, -1]
        ys = [self.head(z)]
        for k in range(dt_query.shape[1]):
            dt = dt_query[:, k : k + 1]
            drift = self.mu(z)
            if self.vjp:
                drift = drift + self.gamma * vjp_term(self.head, z, create_graph=self.training)
                if self.training:
                    drift = drift + self.sigma(z) * torch.randn_like(z) / dt.clamp_min(1e-6).sqrt()
            z = z + drift * dt
            ys.append(self.head(z))
        return torch.stack(ys, 1)


def tensors(data: dict, mean: np.ndarray, std: np.ndarray, mean_gap: float) -> dict[str, torch.Tensor]:
    half = N_POINTS // 2
    dt = np.diff(data["t"], axis=1) / mean_gap
    dt_obs = np.concatenate([np.zeros((len(dt), 1)), dt[:, : half - 1]], 1)

    def f(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    return {
        "x_obs": f((data["obs"][:, :half] - mean) / std),
        "dt_obs": f(dt_obs),
        "dt_query": f(dt),
        "noisy": f((data["obs"] - mean) / std),
        "clean": f((data["clean"] - mean) / std),
    }


def errors(model: Flow, d: dict[str, torch.Tensor], std: np.ndarray) -> dict[str, float]:
    model.eval()
    with torch.no_grad():  # the VJP re-enables autograd locally
        y = torch.cat(
            [
                model(d["x_obs"][i : i + 100], d["dt_obs"][i : i + 100], d["dt_query"][i : i + 100])
                for i in range(0, len(d["x_obs"]), 100)
            ]
        )
    half = N_POINTS // 2
    out = {}
    scale = float(np.mean(std**2))
    for target in ("noisy", "clean"):
        sq = (y - d[target]).pow(2)
        for part, sl in (("reconstruct", slice(0, half)), ("extrapolate", slice(half, None)), ("all", slice(None))):
            v = float(sq[:, sl].mean())
            out[f"{part}_{target}"] = v
            out[f"{part}_{target}_raw_units"] = v * scale
    return out


def split(n_spirals: int, data_seed: int) -> tuple[dict, dict, dict]:
    """The generated spirals as training and held-out tensors (80/20), standardised with the training set's
    position mean and std; returns (train, test, {"mean", "std", "mean_gap"})."""
    data = chen_spirals(n_spirals, data_seed)
    perm = np.random.default_rng(data_seed + 1).permutation(n_spirals)
    n_train = int(0.8 * n_spirals)
    parts = {
        k: {f: v[perm[:n_train]] if k == "train" else v[perm[n_train:]] for f, v in data.items()}
        for k in ("train", "test")
    }
    tr = parts["train"]
    mean, std = tr["obs"].reshape(-1, 2).mean(0), tr["obs"].reshape(-1, 2).std(0)
    mean_gap = float(np.diff(tr["t"], axis=1).mean())
    d_train, d_test = (tensors(parts[k], mean, std, mean_gap) for k in ("train", "test"))
    return d_train, d_test, {"mean": mean, "std": std, "mean_gap": mean_gap}


def train_epoch(
    model: Flow,
    opt: torch.optim.Optimizer,
    d_train: dict[str, torch.Tensor],
    gen: torch.Generator,
    batch_size: int,
    clip_grad_norm: float,
) -> float:
    """One pass over the training spirals in a random order; returns the last mini-batch's MSE."""
    model.train()
    for idx in torch.randperm(len(d_train["x_obs"]), generator=gen).split(batch_size):
        y = model(d_train["x_obs"][idx], d_train["dt_obs"][idx], d_train["dt_query"][idx])
        loss = nn.functional.mse_loss(y, d_train["noisy"][idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if clip_grad_norm:
            nn.utils.clip_grad_norm_(model.parameters(), clip_grad_norm)
        opt.step()
    return loss.item()


def run(
    schedule: SpiralRun = DEFAULT_SCHEDULE,
    out: str = "results/spiral",
    diffusion: str = "constant",
    clip_grad_norm: float = 1.0,
) -> dict:
    from tqdm import tqdm

    seeds, epochs, n_spirals, data_seed, gamma, lr, batch_size, progress = dataclasses.astuple(schedule)
    os.makedirs(out, exist_ok=True)
    d_train, d_test, scale = split(n_spirals, data_seed)
    n_train = len(d_train["x_obs"])
    mean, std, mean_gap = scale["mean"], scale["std"], scale["mean_gap"]
    results = {
        "config": {
            "protocol": "paper",
            "seeds": seeds,
            "epochs": epochs,
            "n_spirals": n_spirals,
            "n_test": n_spirals - n_train,
            "gamma": gamma,
            "diffusion": diffusion,
            "clip_grad_norm": clip_grad_norm,
            "lr": lr,
            "batch_size": batch_size,
            "position_mean": mean.tolist(),
            "position_std": std.tolist(),
            "mean_gap": mean_gap,
        },
        "base": [],
        "vjp": [],
        "seconds": {"base": [], "vjp": []},
    }
    bar = tqdm(total=2 * seeds * epochs, desc="spiral (paper protocol)", unit="epoch", disable=not progress)
    for seed in range(seeds):
        for key in ("base", "vjp"):
            torch.manual_seed(seed)
            model = Flow(vjp=key == "vjp", gamma=gamma, diffusion=diffusion)
            opt = torch.optim.Adam(model.parameters(), lr=lr)
            gen = torch.Generator().manual_seed(seed)
            t0 = time.perf_counter()
            for _ in range(epochs):
                loss = train_epoch(model, opt, d_train, gen, batch_size, clip_grad_norm)
                bar.set_description(f"seed {seed} {key}")
                bar.set_postfix(loss=f"{loss:.4f}")
                bar.update(1)
            results["seconds"][key].append(time.perf_counter() - t0)
            results[key].append(errors(model, d_test, std))
            with open(os.path.join(out, "results_paper.json"), "w") as f:  # finished runs survive an interruption
                json.dump(results, f, indent=2)
    bar.close()
    write_csv(results, os.path.join(out, "results_paper.csv"))
    print(format_table(results))
    return results


def write_csv(results: dict, path: str) -> None:
    """One row per model and seed: every held-out MSE (standardised and in the generator's units)."""
    rows = [{"model": key, "seed": seed, **r} for key in ("base", "vjp") for seed, r in enumerate(results[key])]
    write_csv_rows(rows, path)


def format_table(results: dict) -> str:
    cfg = results["config"]
    lines = [
        f"Spirals, paper protocol: held-out MSE in standardised units ({cfg['n_test']} spirals, "
        f"{cfg['seeds']} seed(s), {cfg['epochs']} epochs; mean +- sample std over seeds)",
        f"{'metric':<24}{'Base Flow':>20}{'VJP-Guided Flow':>20}{'1 - VJP/Base':>14}",
    ]
    for metric in (
        "reconstruct_noisy",
        "extrapolate_noisy",
        "all_noisy",
        "reconstruct_clean",
        "extrapolate_clean",
        "all_clean",
    ):
        b = mean_std([r[metric] for r in results["base"]])
        v = mean_std([r[metric] for r in results["vjp"]])
        lines.append(
            f"{metric:<24}{b[0]:>12.5f} +- {b[1]:.5f}{v[0]:>12.5f} +- {v[1]:.5f}{100 * (1 - v[0] / b[0]):>13.1f}%"
        )
    return "\n".join(lines)
