"""DP-AG's readings pinned: the loss reductions of each preset, the released code's target scale and stop-gradients,
and a trained DP-AG policy that still depends on its observation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from devkit.datasets import REACHING_SPEC, write_reaching_zarr
from devkit.sensitivity import SENSITIVITY_NET, shuffle_sensitivity
from training import data as data_lib
from training import diffusion
from training.config import PolicyConfig
from training.model import DiffusionPolicy

SPEC = REACHING_SPEC
H, A = 16, 2


def cfg(**kw) -> PolicyConfig:
    return PolicyConfig(
        obs_spec=SPEC, action_dim=A, horizon=H, **{"down_dims": (16, 32, 64), "lowdim_hidden": 32, **kw}
    )


def batch(b: int = 6, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"obs": {k: torch.randn(b, 2, 2, generator=g) for k in SPEC}, "action": torch.randn(b, H, A, generator=g)}


def terms_of(c: PolicyConfig, b: dict, init_seed: int = 0, draw_seed: int = 7):
    torch.manual_seed(init_seed)
    p = DiffusionPolicy(c)
    torch.manual_seed(draw_seed)
    return p, *p(b)


def test_each_preset_resolves_its_reading():
    assert (cfg().dp_reduction, cfg().kl_reduction) == ("sum", "sum")  # paper: Eq. 3 and Eq. 16 are sums
    ref = cfg(preset="reference")
    assert (ref.dp_reduction, ref.kl_reduction) == ("mean", "mean")  # released code: F.mse_loss, KL .mean()
    assert cfg(algo="dp").dp_reduction == "mean"  # Diffusion Policy
    with pytest.raises(ValueError, match="dp_reduction"):
        cfg(dp_reduction="max")


def test_sum_and_mean_readings_of_the_dp_loss_differ_by_exactly_horizon_times_action_dim():
    b = batch()
    _, _, t_sum = terms_of(cfg(dp_reduction="sum"), b)
    _, _, t_mean = terms_of(cfg(dp_reduction="mean"), b)
    assert t_sum["loss_dp"].item() == pytest.approx(H * A * t_mean["loss_dp"].item(), rel=1e-6)
    assert t_sum["loss_lh"].item() == pytest.approx(H * A * t_mean["loss_lh"].item(), rel=1e-6)
    # the KL and InfoNCE do not depend on it: the reading only moves L_DP's weight against them
    assert t_sum["loss_kl"].item() == pytest.approx(t_mean["loss_kl"].item(), rel=1e-6)
    assert t_sum["loss_cont"].item() == pytest.approx(t_mean["loss_cont"].item(), rel=1e-6)


def test_kl_reductions_differ_by_the_latent_size():
    b = batch()
    p, _, t_sum = terms_of(cfg(kl_reduction="sum"), b)
    _, _, t_mean = terms_of(cfg(kl_reduction="mean"), b)
    latent = 2 * p.obs_encoder.feature_dim  # n_obs_steps x feature_dim per sample
    assert t_sum["loss_kl"].item() == pytest.approx(latent * t_mean["loss_kl"].item(), rel=1e-5)


def test_target_scale_trains_on_the_scaled_noise():
    b = batch()
    torch.manual_seed(0)
    p = DiffusionPolicy(cfg(algo="dp", target_scale=2.5))
    torch.manual_seed(7)
    _, t = p(b)
    torch.manual_seed(7)  # replay the same draws: noise, then timesteps
    a0 = p.action_normalizer.normalize("action", b["action"])
    noise = torch.randn_like(a0)
    k = torch.randint(0, 100, (a0.shape[0],))
    eps = p.unet(diffusion.add_noise(a0, noise, k, p.alphas_cumprod), k, p.global_cond(b["obs"]))
    assert t["loss_dp"].item() == pytest.approx(torch.nn.functional.mse_loss(eps, 2.5 * noise).item(), rel=1e-6)


def test_reference_likelihood_term_reaches_the_network():
    """--lambda-lh under the reference preset: the likelihood is taken before eps~ becomes a stop-gradient."""
    b = batch()
    p, _, t = terms_of(cfg(preset="reference", lambda_lh=1.0), b)
    grads = torch.autograd.grad(
        t["loss_lh"], list(p.unet.parameters()) + list(p.logvar_head.parameters()), allow_unused=True
    )
    assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0


def test_reference_target_without_a_graph_gives_the_same_gradient():
    """The reference preset computes its stop-gradient eps~ under no_grad when the likelihood term is off; the
    gradient must equal the straightforward version's (eps~ computed with a graph, then detached)."""
    b = batch()
    grads = []
    for lh in (0.0, 1e-30):  # 1e-30: the graph path, a likelihood weight too small to change a float32 gradient
        p, loss, _ = terms_of(cfg(preset="reference", lambda_lh=lh), b)
        loss.backward()
        grads.append([q.grad.clone() for q in p.parameters() if q.grad is not None])
    assert len(grads[0]) == len(grads[1])
    for g0, g1 in zip(*grads):
        torch.testing.assert_close(g0, g1, rtol=1e-5, atol=1e-7)


def test_stop_gradient_on_the_prior_mean_changes_only_the_encoder_gradient_of_the_kl():
    b = batch()
    grads = {}
    for stop in (False, True):
        p, _, t = terms_of(cfg(kl_stop_prior_grad=stop), b)
        enc = list(p.obs_encoder.mlp.parameters())
        grads[stop] = (
            torch.autograd.grad(t["loss_kl"], enc, retain_graph=True),
            torch.autograd.grad(t["loss_kl"], list(p.mu_head.parameters())),
        )
    assert any(not torch.allclose(g0, g1) for g0, g1 in zip(grads[False][0], grads[True][0]))
    for g0, g1 in zip(grads[False][1], grads[True][1]):  # mu's own gradient is the same
        torch.testing.assert_close(g0, g1)


@pytest.mark.slow
def test_trained_paper_dpag_still_depends_on_its_observation(tmp_path):
    """The mean reading of L_DP beside summed KL and InfoNCE made the U-Net ignore the observation: after these
    200 steps its sensitivity is 0.011, the sum reading's 0.135 and DP's 0.242 (bench.shuffle_sensitivity)."""
    d, ends = data_lib.read_replay_buffer(str(write_reaching_zarr(tmp_path / "r.zarr", 8)))
    torch.manual_seed(0)
    p = DiffusionPolicy(cfg(**SENSITIVITY_NET))
    p.set_normalizer(data_lib.normalizer_stats(d, SPEC))
    ds = data_lib.SequenceDataset(d, ends, np.arange(len(ends)), list(SPEC), H, 2, 8)
    opt = torch.optim.AdamW(p.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    first = None
    for _ in range(200):
        loss, t = p(ds.batch(rng.integers(0, len(ds), 32)))
        first = first if first is not None else t["loss_dp"].item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    p.eval()
    held = ds.batch(np.random.default_rng(1).integers(0, len(ds), 64))
    assert shuffle_sensitivity(p, held) > 0.05
    assert t["loss_dp"].item() < first / 3
