"""Irregular-spiral regression: Base Flow vs VJP-Guided Flow (DP-AG paper, Section 6.1).

Run:  python -m experiments.spiral --protocol next-step [--seeds 3] [--epochs 100] [--out DIR]
(the default ``--protocol paper`` is experiments.spiral.paper: the paper's protocol)

Dataset (after the neural-ODE spirals of Chen et al. 2018).  ``n_spirals`` (1,000) 2-D Archimedean
spirals, exactly half counter-clockwise (direction +1) and half clockwise (-1) in shuffled order.
Spiral i has its own angular velocity omega_i ~ U[2 pi, 4 pi] rad per unit time (1 to 2 turns over
the trajectory), start phase ~ U[0, 2 pi), start radius r0 ~ U[0.2, 0.4] and radial growth rate
b ~ U[0.4, 0.8], so r(t) = r0 + b t grows continuously and x(t) = r(t) (cos, sin)(phase + dir omega t).
It is observed at ``n_points`` (100) irregular, strictly increasing times in [0, 1]: t_0 = 0, t_end = 1,
gaps proportional to 0.1 + Exp(1) (so no gap is much below a tenth of the mean gap).  Each spiral gets
its own noise level sigma_i ~ U[0.02, 0.1] and the observations are clean + sigma_i * N(0, I).
The data set is generated once (``--data-seed``) and split 80/20 into training and held-out spirals;
the training seeds only change initialisation and batch order.

Regression task (our reading of "predict the regression output y_theta(z_t)").  One-step-ahead
forecasting on an irregular grid: at every step i the sequence model reads the noisy prefix
(x~_0..x~_i) -- each step's input is (x~_i, dt since the previous point, dt to the next point), dt
scaled by the mean gap -- and predicts the position at the next, irregularly placed time t_{i+1}.
Training targets are the *noisy* next observations (what a real system would have); the reported
metric is the MSE against the *clean* trajectory, x(t_{i+1}), over all held-out spirals, all
n_points-1 steps and both coordinates.  So a model scores well only by denoising and by capturing the
continuous dynamics, which is what the experiment is about.

Models.
  Base Flow:  z_t = LSTM(2 layers, 128 hidden)(inputs)_t,  y = head(z_t),  head = Linear-Tanh-Linear.
  VJP-Guided Flow: the same LSTM and head (same initialisation for a given seed), plus two separate
      linear layers mu_phi(z) and log sigma^2_phi(z), and
          z~_t = mu_phi(z_t) + gamma * sigma_phi(z_t) * (d head(z_t) / d z_t)^T head(z_t)     (Eq. 8)
      where the vector-Jacobian product is a single torch.autograd.grad call with grad_outputs=y
      (create_graph=True while training, so the Jacobian itself is trained).  The regression output is
      read from the evolved latent, y~ = head(z~_t), both in training and at evaluation: as in DP-AG,
      where the latent keeps evolving with the VJP during inference, the evaluation output is the
      deterministic y~ (Eq. 8 has no sampled noise: the VJP takes the place of the Gaussian epsilon).
      Loss = MSE(y~, target) + lambda_KL * KL(N(mu, sigma^2) || N(z_t, I)), the KL of Eq. 16 summed over
      the latent dimensions and averaged over batch and time.  gamma = 1 and lambda_KL = 1 are the
      paper's defaults; no hyper-parameter was tuned on the held-out spirals.
  Both: Adam, lr 1e-3, batch 32, 100 epochs (``--epochs``), MSE on every step of every sequence.

Output: a tqdm bar while training, a table of held-out MSE (mean and sample std over seeds) and the
relative improvement 1 - MSE_vjp / MSE_base, ``DIR/results.json`` and ``DIR/spiral.png`` (predicted
trajectories of three held-out spirals and the first two PCA components of the latent the output is
read from, z for the Base Flow and z~ for the VJP-Guided Flow, coloured by time; models of the first
seed).  The paper reports 0.0095 vs 0.0052 (45% lower); its data scale is not given, so only the
relative improvement is comparable.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

from experiments.spiral import DEFAULT_SCHEDULE, SpiralRun
from training.evaluate.stats import mean_std
from training.outputs import pyplot

if TYPE_CHECKING:
    from tqdm import tqdm

HIDDEN = 128
LAYERS = 2
SIGMA_RANGE = (0.02, 0.1)
OMEGA_RANGE = (2 * math.pi, 4 * math.pi)
R0_RANGE = (0.2, 0.4)
GROWTH_RANGE = (0.4, 0.8)
TRAIN_FRACTION = 0.8
PLOT_SPIRALS = 3


def observed(t: np.ndarray, clean: np.ndarray, sigma: np.ndarray, rng: np.random.Generator, **labels) -> dict:
    """Spirals as float32 arrays: their times, clean points and noisy observations (Gaussian noise of std ``sigma``
    per spiral, drawn from ``rng``), with their ``labels``."""
    obs = clean + sigma[:, None, None] * rng.standard_normal(clean.shape)
    arrays = {"t": t, "clean": clean, "obs": obs, "sigma": sigma}
    return {**{k: v.astype(np.float32) for k, v in arrays.items()}, **labels}


def make_spirals(n_spirals: int = 1000, n_points: int = 100, seed: int = 0) -> dict[str, np.ndarray]:
    """Generate the irregular noisy spiral data set.

    Returns float32 ``t`` (N, P), ``clean`` (N, P, 2), ``obs`` (N, P, 2), ``sigma`` (N,), ``omega`` (N,)
    and int64 ``direction`` (N,) with +1 counter-clockwise and -1 clockwise.
    """
    if n_spirals < 2 or n_spirals % 2:
        raise ValueError(
            f"n_spirals must be an even number >= 2 (half clockwise, half counter-clockwise), got {n_spirals}"
        )
    if n_points < 3:
        raise ValueError(f"n_points must be >= 3, got {n_points}")
    rng = np.random.default_rng(seed)
    direction = rng.permutation(np.repeat(np.array([1, -1], dtype=np.int64), n_spirals // 2))
    gaps = 0.1 + rng.exponential(1.0, size=(n_spirals, n_points - 1))
    t = np.concatenate([np.zeros((n_spirals, 1)), np.cumsum(gaps, axis=1)], axis=1)
    t /= t[:, -1:]
    omega = rng.uniform(*OMEGA_RANGE, size=n_spirals)
    phase0 = rng.uniform(0.0, 2 * math.pi, size=n_spirals)
    r0 = rng.uniform(*R0_RANGE, size=n_spirals)
    growth = rng.uniform(*GROWTH_RANGE, size=n_spirals)
    angle = phase0[:, None] + direction[:, None] * omega[:, None] * t
    radius = r0[:, None] + growth[:, None] * t
    clean = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=-1)
    sigma = rng.uniform(*SIGMA_RANGE, size=n_spirals)
    return observed(t, clean, sigma, rng, omega=omega.astype(np.float32), direction=direction)


def sequence_tensors(data: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """Model inputs and one-step-ahead targets.

    ``inputs`` (N, P-1, 4): (x~_i, y~_i, dt_prev_i, dt_next_i) for i = 0..P-2, dt in units of the mean gap
    (dt_prev_0 = 0); ``target_noisy`` / ``target_clean`` (N, P-1, 2): the noisy / clean point at t_{i+1}.
    """
    t = data["t"]
    n_gaps = t.shape[1] - 1
    dt = np.diff(t, axis=1) * n_gaps  # mean gap is 1 / n_gaps
    dt_prev = np.concatenate([np.zeros((t.shape[0], 1), np.float32), dt[:, :-1]], axis=1)
    inputs = np.concatenate([data["obs"][:, :-1], dt_prev[..., None], dt[..., None]], axis=-1)
    return {
        "inputs": torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float32)),
        "target_noisy": torch.from_numpy(np.ascontiguousarray(data["obs"][:, 1:])),
        "target_clean": torch.from_numpy(np.ascontiguousarray(data["clean"][:, 1:])),
    }


class BaseFlow(nn.Module):
    """2-layer LSTM encoder z_t and an MLP head y_theta(z_t)."""

    def __init__(self, in_dim: int = 4, hidden: int = HIDDEN, out_dim: int = 2):
        super().__init__()
        self.lstm = nn.LSTM(in_dim, hidden, num_layers=LAYERS, batch_first=True)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, out_dim))

    def encode(self, inputs: torch.Tensor) -> torch.Tensor:
        return self.lstm(inputs)[0]

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns (prediction, latent the prediction is read from, extra loss)."""
        z = self.encode(inputs)
        return self.head(z), z, z.new_zeros(())


def vjp_term(head: nn.Module, z: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """(d head(z) / d z)^T head(z) for every row of z, by one reverse-mode call with grad_outputs=y."""
    with torch.enable_grad():
        if not z.requires_grad:
            z = z.detach().requires_grad_(True)
        y = head(z)
        (vjp,) = torch.autograd.grad(y, z, grad_outputs=y, create_graph=create_graph)
    return vjp


class VJPFlow(BaseFlow):
    """Base Flow plus the action(output)-guided latent z~ = mu(z) + gamma sigma(z) * J^T y."""

    def __init__(
        self, in_dim: int = 4, hidden: int = HIDDEN, out_dim: int = 2, gamma: float = 1.0, kl_weight: float = 1.0
    ):
        super().__init__(in_dim, hidden, out_dim)
        self.mu = nn.Linear(hidden, hidden)
        self.logvar = nn.Linear(hidden, hidden)
        self.gamma = gamma
        self.kl_weight = kl_weight

    def evolve(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns (z~, KL(N(mu, sigma^2) || N(z, I)) summed over latent dims, averaged over the rest)."""
        mu = self.mu(z)
        logvar = self.logvar(z)
        sigma = torch.exp(0.5 * logvar)
        z_tilde = mu + self.gamma * sigma * vjp_term(self.head, z, create_graph=self.training)
        kl = 0.5 * (logvar.exp() + (mu - z) ** 2 - 1.0 - logvar).sum(-1).mean()
        return z_tilde, kl

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        z = self.encode(inputs)
        z_tilde, kl = self.evolve(z)
        return self.head(z_tilde), z_tilde, self.kl_weight * kl


def predict(model: BaseFlow, inputs: torch.Tensor, batch: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Evaluation-mode predictions and read-out latents, detached."""
    model.eval()
    preds, latents = [], []
    with torch.no_grad():  # the VJP model re-enables autograd locally for its vector-Jacobian product
        for i in range(0, inputs.shape[0], batch):
            y, z, _ = model(inputs[i : i + batch])
            preds.append(y.detach())
            latents.append(z.detach())
    return torch.cat(preds), torch.cat(latents)


def train_model(
    model: BaseFlow,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    epochs: int,
    seed: int,
    lr: float = 1e-3,
    batch_size: int = 32,
    bar: tqdm | None = None,
) -> list[float]:
    """Adam on MSE(prediction, target) + the model's extra loss; returns the mean loss of each epoch."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(seed)
    history = []
    for _ in range(epochs):
        model.train()
        total, count = 0.0, 0
        for idx in torch.randperm(inputs.shape[0], generator=gen).split(batch_size):
            y, _, extra = model(inputs[idx])
            loss = nn.functional.mse_loss(y, targets[idx]) + extra
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
            count += len(idx)
        history.append(total / count)
        if bar is not None:
            bar.set_postfix(loss=f"{history[-1]:.5f}")
            bar.update(1)
    return history


def pca2(latents: np.ndarray) -> np.ndarray:
    """Project (..., D) latents on their first two principal components (fitted on all of them)."""
    flat = latents.reshape(-1, latents.shape[-1]).astype(np.float64)
    centred = flat - flat.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return (centred @ vt[:2].T).reshape(*latents.shape[:-1], 2)


def save_figure(
    path: str, data: dict[str, np.ndarray], panels: list[tuple[str, np.ndarray, np.ndarray, float]]
) -> None:
    """panels: (title, predictions (S, P-1, 2), latents (S, P-1, D), held-out MSE) for the plotted spirals."""
    plt = pyplot()

    colours = plt.get_cmap("tab10").colors
    fig, axes = plt.subplots(2, len(panels), figsize=(6 * len(panels), 11), squeeze=False)
    for col, (title, preds, latents, mse) in enumerate(panels):
        ax = axes[0, col]
        for s in range(preds.shape[0]):
            c = colours[s % len(colours)]
            ax.plot(data["clean"][s, :, 0], data["clean"][s, :, 1], color="0.6", lw=1)
            ax.scatter(data["obs"][s, :, 0], data["obs"][s, :, 1], color=c, s=6, alpha=0.35)
            ax.plot(preds[s, :, 0], preds[s, :, 1], color=c, lw=1.6)
        ax.set_title(f"{title}: next-point predictions\n(grey clean, dots noisy input; held-out MSE {mse:.5f})")
        ax.set_aspect("equal")
        ax = axes[1, col]
        proj = pca2(latents)
        steps = np.arange(proj.shape[1])
        for s in range(proj.shape[0]):
            ax.plot(proj[s, :, 0], proj[s, :, 1], color=colours[s % len(colours)], lw=0.8, alpha=0.7)
            sc = ax.scatter(proj[s, :, 0], proj[s, :, 1], c=steps, cmap="viridis", s=8)
        latent_name = "z~ (VJP-evolved)" if "VJP" in title else "z"
        ax.set_title(f"{title}: latent {latent_name}, first 2 PCA components")
        fig.colorbar(sc, ax=ax, label="time step")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(results: dict) -> str:
    cfg = results["config"]
    lines = [
        f"Irregular spirals: held-out one-step-ahead MSE vs the clean trajectory "
        f"({cfg['n_test']} held-out spirals, {cfg['seeds']} seed(s), {cfg['epochs']} epochs; "
        "std = sample std over seeds)",
        f"{'model':<17}{'MSE mean':>12}{'MSE std':>12}   per seed",
    ]
    for key, name in (("base", "Base Flow"), ("vjp", "VJP-Guided Flow")):
        m, s, _ = mean_std(results[key])
        lines.append(f"{name:<17}{m:>12.5f}{s:>12.5f}   " + " ".join(f"{v:.5f}" for v in results[key]))
    base_m = mean_std(results["base"])[0]
    vjp_m = mean_std(results["vjp"])[0]
    paired = [100.0 * (1 - v / b) for b, v in zip(results["base"], results["vjp"])]
    pm, ps, _ = mean_std(paired)
    lines.append(
        f"Relative improvement 1 - VJP/Base: {100.0 * (1 - vjp_m / base_m):.1f}% (of the means); "
        f"per seed {pm:.1f} +/- {ps:.1f}%   [paper: 0.0095 vs 0.0052, 45.3%]"
    )
    return "\n".join(lines)


def run(
    schedule: SpiralRun = DEFAULT_SCHEDULE,
    out: str = "outputs/spiral",
    n_points: int = 100,
    kl_weight: float = 1.0,
) -> dict:
    from tqdm import tqdm

    seeds, epochs, n_spirals, data_seed, gamma, lr, batch_size, progress = dataclasses.astuple(schedule)
    os.makedirs(out, exist_ok=True)
    data = make_spirals(n_spirals, n_points, data_seed)
    tensors = sequence_tensors(data)
    n_train = int(round(TRAIN_FRACTION * n_spirals))
    perm = np.random.default_rng(data_seed + 1).permutation(n_spirals)
    train_idx, test_idx = torch.from_numpy(perm[:n_train]), torch.from_numpy(perm[n_train:])
    x_train, y_train = tensors["inputs"][train_idx], tensors["target_noisy"][train_idx]
    x_test, y_test = tensors["inputs"][test_idx], tensors["target_clean"][test_idx]
    plot_data = {k: data[k][perm[n_train:][:PLOT_SPIRALS]] for k in ("clean", "obs")}

    results = {
        "config": {
            "seeds": seeds,
            "epochs": epochs,
            "n_spirals": n_spirals,
            "n_points": n_points,
            "n_train": n_train,
            "n_test": n_spirals - n_train,
            "data_seed": data_seed,
            "gamma": gamma,
            "kl_weight": kl_weight,
            "lr": lr,
            "batch_size": batch_size,
            "hidden": HIDDEN,
            "lstm_layers": LAYERS,
            "torch_threads": torch.get_num_threads(),
        },
        "base": [],
        "vjp": [],
        "final_train_loss": {"base": [], "vjp": []},
        "seconds": {"base": [], "vjp": []},
    }
    panels = []
    bar = tqdm(total=2 * seeds * epochs, desc="spiral", unit="epoch", disable=not progress)
    for seed in range(seeds):
        for key, cls, kwargs in (("base", BaseFlow, {}), ("vjp", VJPFlow, {"gamma": gamma, "kl_weight": kl_weight})):
            torch.manual_seed(seed)  # same LSTM and head initialisation for both models of a seed
            model = cls(**kwargs)
            bar.set_description(f"seed {seed} {key}")
            start = time.perf_counter()
            history = train_model(model, x_train, y_train, epochs, seed, lr=lr, batch_size=batch_size, bar=bar)
            results["seconds"][key].append(time.perf_counter() - start)
            preds, latents = predict(model, x_test)
            mse = float(nn.functional.mse_loss(preds, y_test))
            results[key].append(mse)
            results["final_train_loss"][key].append(history[-1])
            if seed == 0:
                name = "Base Flow" if key == "base" else "VJP-Guided Flow"
                panels.append((name, preds[:PLOT_SPIRALS].numpy(), latents[:PLOT_SPIRALS].numpy(), mse))
    bar.close()
    results["png"] = os.path.join(out, "spiral.png")
    save_figure(results["png"], plot_data, panels)
    results["table"] = format_table(results)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(results, f, indent=2)
    return results
