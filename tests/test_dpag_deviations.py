"""The three departures from the paper's equations, each a PolicyConfig flag whose paper reading does what it says."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training import diffusion
from training.config import PolicyConfig
from training.model import DiffusionPolicy, limits_stats

SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "environment_state": {"shape": [16], "dtype": "float32", "image": False},
}


def policy(**kw) -> DiffusionPolicy:
    torch.manual_seed(0)
    p = DiffusionPolicy(PolicyConfig(obs_spec=SPEC, action_dim=2, down_dims=(16, 32, 64), **kw))
    rng = np.random.default_rng(0)
    p.set_normalizer(
        {k: limits_stats(rng.random((50, n))) for k, n in (("action", 2), ("agent_pos", 2), ("environment_state", 16))}
    )
    return p


def batch(n: int = 8) -> dict:
    g = torch.Generator().manual_seed(1)
    obs = {"agent_pos": torch.rand(n, 2, 2, generator=g), "environment_state": torch.rand(n, 2, 16, generator=g)}
    return {"obs": obs, "action": torch.rand(n, 16, 2, generator=g)}


def steps_drawn(p: DiffusionPolicy, monkeypatch) -> torch.Tensor:
    seen = []
    real = diffusion.add_noise

    def spy(x, noise, t, ac):
        seen.append(t.clone())
        return real(x, noise, t, ac)

    monkeypatch.setattr(diffusion, "add_noise", spy)
    torch.manual_seed(2)
    p(batch(32))
    return seen[0]


def test_same_step_negatives_draw_one_diffusion_step_for_the_mini_batch(monkeypatch):
    assert len(set(steps_drawn(policy(), monkeypatch).tolist())) > 1
    assert len(set(steps_drawn(policy(contrastive_negatives="same_step"), monkeypatch).tolist())) == 1


def test_a_sampled_static_latent_is_served_at_its_posterior_mean():
    p = policy(static_latent="sample")
    b = batch()
    h = p.obs_encoder(b["obs"])
    assert torch.allclose(p.global_cond(b["obs"]), p.mu_head(h).flatten(1))
    assert torch.allclose(policy().global_cond(b["obs"]), h.flatten(1))  # the default conditions on h itself


def conditions_in_training(p: DiffusionPolicy, monkeypatch, seed: int) -> torch.Tensor:
    """The global condition of the static path's U-Net call (the first) in one training step."""
    seen = []
    real = p.unet.forward
    monkeypatch.setattr(p.unet, "forward", lambda x, t, cond: seen.append(cond.detach().clone()) or real(x, t, cond))
    torch.manual_seed(seed)
    p(batch())
    return seen[0]


def test_a_sampled_static_latent_is_drawn_in_training(monkeypatch):
    shipped, sampled = policy(), policy(static_latent="sample")
    h = shipped.obs_encoder(batch()["obs"]).flatten(1).detach()
    assert torch.allclose(conditions_in_training(shipped, monkeypatch, 3), h)  # h itself, whatever the seed
    a, b = (conditions_in_training(sampled, monkeypatch, s) for s in (3, 4))
    mean = sampled.global_cond(batch()["obs"]).detach()
    assert not torch.allclose(a, b) and not torch.allclose(a, mean)  # z_t = mu + sigma eps, a new eps each step


def test_a_posterior_that_reads_the_action_changes_with_the_noisy_chunk():
    p = policy(posterior_input="feature_action")
    assert p.mu_head.in_features == p.obs_encoder.feature_dim + 16 * 2
    h = p.obs_encoder(batch()["obs"])
    mu_a, _ = p.posterior(h, torch.zeros(8, 16, 2))
    mu_b, _ = p.posterior(h, torch.ones(8, 16, 2))
    assert not torch.allclose(mu_a, mu_b)
    loss, _ = p(batch())
    loss.backward()
    assert p.mu_head.weight.grad[:, -32:].abs().sum() > 0


def test_the_flags_are_checked():
    with pytest.raises(ValueError, match="static_latent must be one of"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, static_latent="median")
    with pytest.raises(ValueError, match="does not have when serving"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, static_latent="sample", posterior_input="feature_action")
