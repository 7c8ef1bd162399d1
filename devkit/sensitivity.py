"""How an action responds to an observation: Jacobians of a policy's first executed row and of a scripted expert,
and the summaries that tell a policy that steers by the object from one that copies its own position
(``python -m bench.sensitivity``; tested in tests/test_sensitivity.py); and how much a noise predictor's output
depends on its observation (``python -m bench.shuffle_sensitivity``, tests/test_dpag_fidelity.py)."""

from __future__ import annotations

import copy

import numpy as np
import torch

from training import diffusion
from training.model import DiffusionPolicy

# the network of the DP-AG observation-dependence test and of bench.shuffle_sensitivity: two U-Net levels make
# DP-AG's double backward cheaper than three, and the readings still separate
SENSITIVITY_NET = {"down_dims": (16, 32), "lowdim_hidden": 64}


def summarise(je: np.ndarray, jp: np.ndarray) -> dict:
    """Medians over states of the expert's and the policy's Jacobians (n, action_dim, coords): their norms; the share
    of the expert's response the policy reproduces (its projection on J_expert: 1 all of it, 0 none), on the states
    where the expert responds; and what the policy responds beyond that projection."""
    ne, npol = np.linalg.norm(je, axis=(1, 2)), np.linalg.norm(jp, axis=(1, 2))
    responds = ne > 0.1
    share = np.where(responds, np.einsum("nij,nij->n", jp, je) / np.maximum(ne, 1e-9) ** 2, 0.0)
    beyond = np.linalg.norm(jp - share[:, None, None] * je, axis=(1, 2))
    return {
        "expert_gain": float(np.median(ne)),
        "policy_gain": float(np.median(npol)),
        "followed": float(np.median(share[responds])) if responds.any() else None,
        "unexpected_gain": float(np.median(beyond)),
    }


def across_gains(j: np.ndarray, axes: list[tuple[int, np.ndarray]]) -> np.ndarray:
    """Per state, how far the action moves across the push line when the key moves across it by one unit: n^T J n
    with n the unit normal of the push direction, J the 2 x 2 block of the key's coordinates (n, action_dim, 2 or
    2 x objects: then the block of the object being pushed). Along the line the pusher touches the candy in every
    demonstration, so only this component says whether a policy steers by the candy (1) or by itself (0)."""
    gains = []
    for jac, (active, d) in zip(j, axes):
        n = np.array([-d[1], d[0]])
        block = jac if jac.shape[1] == 2 else jac[:, 2 * active : 2 * active + 2]
        gains.append(float(n @ block @ n))
    return np.array(gains)


def policy_jacobian(first_row, stack: dict[str, np.ndarray], key: str, coords: list[int], delta: float) -> np.ndarray:
    """d(first executed row) / d(key[coords]), (action_dim, len(coords)), every observation frame shifted alike."""
    variants = [stack]
    for j in coords:
        shifted = {k: v.astype(np.float32, copy=True) for k, v in stack.items()}
        shifted[key].reshape(len(shifted[key]), -1)[:, j] += delta
        variants.append(shifted)
    rows = first_row({k: np.stack([v[k] for v in variants]) for k in stack})
    return ((rows[1:] - rows[0]) / delta).T


def expert_jacobian(expert, obs: dict, key: str, coords: list[int], delta: float, action: np.ndarray) -> np.ndarray:
    """The same Jacobian for the expert, each shift acted on by a fresh copy of its state before this tick."""
    cols = []
    for j in coords:
        shifted = {k: np.array(v, dtype=float, copy=True) for k, v in obs.items()}
        shifted[key].reshape(-1)[j] += delta
        cols.append((np.asarray(copy.deepcopy(expert).act(shifted), dtype=float) - action) / delta)
    return np.array(cols).T


def shuffle_sensitivity(p: DiffusionPolicy, b: dict) -> float:
    """Relative change of eps_theta when the observations are permuted within the batch (0: ignores them)."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        a0 = p.action_normalizer.normalize("action", b["action"])
        noise = torch.randn(a0.shape, generator=g)
        k = torch.randint(0, 100, (a0.shape[0],), generator=g)
        a_k = diffusion.add_noise(a0, noise, k, p.alphas_cumprod)
        cond = p.global_cond(b["obs"])
        perm = torch.randperm(len(cond), generator=g)
        e, e_shuffled = p.unet(a_k, k, cond), p.unet(a_k, k, cond[perm])
    return ((e - e_shuffled).pow(2).mean() / e.pow(2).mean()).sqrt().item()
