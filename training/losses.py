"""DP-AG's extra terms: the action-guided VJP, the cycle-consistent InfoNCE and the KL regulariser."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def vjp(eps: torch.Tensor, h: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """(d eps / d h)^T eps with one reverse-mode pass; the Jacobian is never built."""
    (g,) = torch.autograd.grad(eps, h, grad_outputs=eps, create_graph=create_graph, retain_graph=True)
    return g


def info_nce(eps: torch.Tensor, eps_tilde: torch.Tensor, tau: float, exclude_positive: bool) -> torch.Tensor:
    """InfoNCE over the mini-batch on cosine similarity of flattened noise predictions.

    exclude_positive=True is the paper's Eq. 8 (denominator over j != i); False is the standard
    cross-entropy form used by the released code (denominator over all j).
    """
    u = F.normalize(eps.flatten(1), dim=1)
    v = F.normalize(eps_tilde.flatten(1), dim=1)
    logits = u @ v.T / tau
    if not exclude_positive:
        return F.cross_entropy(logits, torch.arange(len(logits), device=logits.device))
    if len(logits) < 2:
        raise ValueError("the paper's InfoNCE needs a mini-batch of at least 2 (its denominator is j != i)")
    eye = torch.eye(len(logits), dtype=torch.bool, device=logits.device)
    return (torch.logsumexp(logits.masked_fill(eye, float("-inf")), dim=1) - logits.diagonal()).mean()


def info_nce_floor(batch: int, tau: float, exclude_positive: bool) -> float:
    """:func:`info_nce` when every positive pair is aligned (cosine 1) and every negative orthogonal (cosine 0):
    log(B - 1) - 1/tau for the paper's form, log(e^(1/tau) + B - 1) - 1/tau for the released one. Random
    high-dimensional predictions are about orthogonal, so the term has little gradient left once it is here."""
    if exclude_positive:
        return math.log(batch - 1) - 1.0 / tau
    return math.log(math.exp(1.0 / tau) + batch - 1) - 1.0 / tau


def kl_to_prior(mu: torch.Tensor, logvar: torch.Tensor, prior_mean: torch.Tensor | None, reduce: str) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(prior_mean, I)); prior_mean None means N(0, I).

    reduce="sum": summed over latent dims, mean over the batch (paper's Eq. 16);
    reduce="mean": mean over all elements (released code).
    """
    diff = mu if prior_mean is None else mu - prior_mean
    kl = 0.5 * (logvar.exp() + diff.pow(2) - 1 - logvar)
    if reduce == "sum":
        return kl.flatten(1).sum(1).mean()
    if reduce == "mean":
        return kl.mean()
    raise ValueError(f"reduce must be 'sum' or 'mean', got {reduce!r}")
