"""Training core: the DP-AG maths against closed forms and autograd, the samplers, checkpoints, resume and DDP."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import REPO, TINY_TRAIN_ARGS, run_cli

from training import data as data_lib
from training import diffusion, losses
from training.config import PolicyConfig
from training.model import DiffusionPolicy, limits_stats

LOWDIM_SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "goal": {"shape": [2], "dtype": "float32", "image": False},
}


def tiny_cfg(**kw) -> PolicyConfig:
    return PolicyConfig(obs_spec=LOWDIM_SPEC, action_dim=2, down_dims=(16, 32, 64), lowdim_hidden=32, **kw)


def random_batch(b: int = 6, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": {k: torch.randn(b, 2, 2, generator=g) for k in LOWDIM_SPEC},
        "action": torch.randn(b, 16, 2, generator=g),
    }


# ---------------------------------------------------------------------------------------------- maths


def test_vjp_equals_explicit_jacobian_transpose_times_eps():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Mish(), torch.nn.Linear(7, 3))
    h = torch.randn(4, 5, requires_grad=True)
    eps = net(h)
    got = losses.vjp(eps, h, create_graph=False)
    for i in range(4):
        jac = torch.autograd.functional.jacobian(net, h[i].detach())  # (3, 5)
        torch.testing.assert_close(got[i], jac.T @ net(h[i].detach()), atol=1e-5, rtol=0)


def test_vjp_through_the_unet_matches_jacobian():
    torch.manual_seed(0)
    policy = DiffusionPolicy(tiny_cfg())
    h = torch.randn(1, 2, policy.obs_encoder.feature_dim, requires_grad=True)
    x, t = torch.randn(1, 16, 2), torch.tensor([7])

    def eps_of(hh):
        return policy.unet(x, t, hh.reshape(1, -1)).reshape(-1)

    got = losses.vjp(policy.unet(x, t, h.flatten(1)), h, create_graph=False).reshape(-1)
    jac = torch.autograd.functional.jacobian(eps_of, h.detach())  # (32, 1, 2, F)
    want = jac.reshape(32, -1).T @ eps_of(h.detach())
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)


def test_info_nce_both_denominators_against_hand_computation():
    eps = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    eps_t = torch.tensor([[2.0, 0.0], [1.0, 1.0], [-1.0, 1.0]])
    tau = 0.5
    sim = np.array([[float(F.cosine_similarity(eps[i], eps_t[j], dim=0)) for j in range(3)] for i in range(3)]) / tau
    paper = np.mean([-sim[i, i] + math.log(sum(math.exp(sim[i, j]) for j in range(3) if j != i)) for i in range(3)])
    full = np.mean([-sim[i, i] + math.log(sum(math.exp(sim[i, j]) for j in range(3))) for i in range(3)])
    assert float(losses.info_nce(eps, eps_t, tau, exclude_positive=True)) == pytest.approx(paper, abs=1e-6)
    assert float(losses.info_nce(eps, eps_t, tau, exclude_positive=False)) == pytest.approx(full, abs=1e-6)
    # flattening: (B, H, A) inputs give the same as their (B, H*A) views
    e3, t3 = torch.randn(4, 3, 2), torch.randn(4, 3, 2)
    assert torch.allclose(losses.info_nce(e3, t3, 0.8, True), losses.info_nce(e3.flatten(1), t3.flatten(1), 0.8, True))


def test_kl_both_priors_hand_computed_and_monte_carlo():
    mu = torch.tensor([[0.5, -1.0], [2.0, 0.0]])
    logvar = torch.tensor([[0.0, math.log(4.0)], [math.log(0.25), -1.0]])
    h = torch.tensor([[0.0, 1.0], [1.5, 0.5]])
    var = logvar.exp()

    def per(m, v, lv):
        return 0.5 * (v + m**2 - 1 - lv)

    want_paper = float((per(mu - h, var, logvar)).sum(1).mean())
    want_ref = float(per(mu, var, logvar).mean())
    assert float(losses.kl_to_prior(mu, logvar, h, "sum")) == pytest.approx(want_paper, abs=1e-6)
    assert float(losses.kl_to_prior(mu, logvar, None, "mean")) == pytest.approx(want_ref, abs=1e-6)
    # Monte-Carlo: E_q[log q(z) - log p(z)] with p = N(h, I)
    g = torch.Generator().manual_seed(0)
    z = mu + var.sqrt() * torch.randn(400_000, *mu.shape, generator=g)
    log_q = -0.5 * ((z - mu) ** 2 / var + logvar + math.log(2 * math.pi))
    log_p = -0.5 * ((z - h) ** 2 + math.log(2 * math.pi))
    mc = float((log_q - log_p).sum(-1).mean(0).mean())
    assert mc == pytest.approx(want_paper, rel=0.02)


def test_noise_schedule_closed_form():
    k = 100
    ac = diffusion.alphas_cumprod(k)

    def f(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = diffusion.squaredcos_cap_v2(k)
    assert betas.max() <= 0.999 and betas[-1] == pytest.approx(0.999)
    # uncapped steps: alphas_cumprod telescopes to alpha_bar((t+1)/K) / alpha_bar(0)
    for t in (0, 10, 50, 90):
        assert ac[t] == pytest.approx(f((t + 1) / k) / f(0), rel=1e-9)
    assert np.all(np.diff(ac) < 0)


@pytest.mark.parametrize("steps", [100, 16, 10, 1])
def test_sampler_with_oracle_noise_predictor_returns_the_clean_sample(steps):
    ac = diffusion.alphas_cumprod(100)
    act = torch.tensor(ac, dtype=torch.float32)
    x0 = torch.rand(3, 16, 2) * 1.8 - 0.9

    def oracle(x, t):
        a = act[t].view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    noise = torch.randn(3, diffusion.n_noise(steps, 100), 16, 2)
    out = diffusion.sample(oracle, noise, steps, ac)
    assert (out - x0).abs().max() < 1e-4


def test_torch_sampler_matches_numpy_sampler():
    from server import sampler as np_sampler

    ac = diffusion.alphas_cumprod(100)
    np.testing.assert_allclose(np_sampler.alphas_cumprod(100), ac, rtol=0, atol=1e-15)
    w = torch.randn(2, 2) * 0.3

    def eps_t(x, t):
        return x @ w + 0.01 * t.float().view(-1, 1, 1)

    for steps in (100, 10):
        noise = np.stack([np_sampler.draw_noise(s, 16, 2, steps, 100) for s in range(3)])
        got = np_sampler.sample(
            lambda x, t: (torch.from_numpy(x) @ w + 0.01 * torch.from_numpy(t).float().view(-1, 1, 1)).numpy(),
            noise,
            steps,
            ac,
            True,
            1.0,
        )
        want = diffusion.sample(eps_t, torch.from_numpy(noise), steps, ac).numpy()
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_limits_normaliser_maps_range_to_unit_interval():
    x = np.array([[0.0, 5.0, 3.0], [2.0, 7.0, 3.0], [1.0, 6.0, 3.0]], np.float32)
    s = limits_stats(x)
    n = x * np.array(s["scale"]) + np.array(s["offset"])
    np.testing.assert_allclose(n[:, :2].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(n[:, :2].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(n[:, 2], 0, atol=1e-6)  # a constant dimension maps to 0


# ---------------------------------------------------------------------------------------------- models


DIAGNOSTICS = {"info_nce_floor", "vjp_step_to_feature", "eps_tilde_gap"}


def test_info_nce_floor_is_its_value_with_aligned_positives_and_orthogonal_negatives():
    from training import losses

    eps = torch.eye(8).reshape(8, 2, 4)  # 8 orthogonal predictions, each its own evolved one
    for exclude in (True, False):
        floor = losses.info_nce_floor(8, 0.8, exclude_positive=exclude)
        assert losses.info_nce(eps, eps.clone(), 0.8, exclude_positive=exclude).item() == pytest.approx(floor, rel=1e-6)
    assert losses.info_nce_floor(64, 0.8, True) == pytest.approx(math.log(63) - 1.25)


def test_dpag_diagnostics_measure_the_vjp_step_and_the_evolved_gap():
    batch = random_batch()
    torch.manual_seed(0)
    _, off = DiffusionPolicy(tiny_cfg(algo="dpag", preset="reference", gamma=0.0))(batch)
    assert off["vjp_step_to_feature"].item() == 0.0 and off["eps_tilde_gap"].item() == 0.0  # z~ = h exactly
    torch.manual_seed(0)
    _, on = DiffusionPolicy(tiny_cfg(algo="dpag", preset="reference", gamma=4.0))(batch)
    assert on["vjp_step_to_feature"].item() > 0 and on["eps_tilde_gap"].item() > 0
    assert not any(t.requires_grad for k, t in on.items() if k in DIAGNOSTICS)


def test_dpag_with_gamma_zero_and_extra_losses_off_is_dp_exactly():
    torch.manual_seed(3)
    dp = DiffusionPolicy(tiny_cfg(algo="dp"))
    torch.manual_seed(3)
    ag = DiffusionPolicy(
        tiny_cfg(algo="dpag", gamma=0.0, lambda_cont=0.0, lambda_kl=0.0, lambda_lh=0.0, dp_reduction="mean")
    )
    batch = random_batch()
    torch.manual_seed(11)
    loss_dp, _ = dp(batch)
    torch.manual_seed(11)
    loss_ag, terms = ag(batch)
    assert loss_ag.item() == loss_dp.item()
    assert set(terms) == {"loss_dp", "loss_cont", "loss_kl", "loss_lh"} | DIAGNOSTICS
    loss_dp.backward(), loss_ag.backward()
    for (name, p), q in zip(dp.named_parameters(), ag.parameters()):
        torch.testing.assert_close(p.grad, q.grad, atol=0, rtol=0, msg=name)


def test_dpag_loss_composition_and_presets():
    batch = random_batch()
    torch.manual_seed(0)
    paper = DiffusionPolicy(tiny_cfg(lambda_cont=1.0, lambda_kl=1.0, lambda_lh=0.5))
    torch.manual_seed(5)
    loss, t = paper(batch)
    assert loss.item() == pytest.approx(
        (t["loss_dp"] + t["loss_cont"] + t["loss_kl"] + 0.5 * t["loss_lh"]).item(), rel=1e-6
    )
    assert paper.mu_head is not None and paper.logvar_head is not None
    ref = DiffusionPolicy(tiny_cfg(preset="reference"))
    assert ref.mu_head is None  # mu = h in the released code
    # reference: eps~ is a stop-gradient target, so the contrastive term reaches the unet through eps_k only
    torch.manual_seed(5)
    _, t = ref(batch)
    grads = torch.autograd.grad(t["loss_cont"], list(ref.logvar_head.parameters()), allow_unused=True)
    assert all(g is None for g in grads)
    torch.manual_seed(5)
    _, t = paper(batch)
    grads = torch.autograd.grad(t["loss_cont"], list(paper.logvar_head.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_image_policy_trains_and_samples():
    spec = {
        "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
        "camera": {"shape": [32, 32, 3], "dtype": "uint8", "image": True},
    }
    cfg = PolicyConfig(obs_spec=spec, action_dim=2, down_dims=(16, 32, 64), crop_shape=(28, 28))
    policy = DiffusionPolicy(cfg)
    batch = {
        "obs": {
            "agent_pos": torch.randn(3, 2, 2),
            "camera": torch.randint(0, 256, (3, 2, 32, 32, 3), dtype=torch.uint8),
        },
        "action": torch.randn(3, 16, 2),
    }
    loss, _ = policy(batch)
    loss.backward()
    assert all(p.grad is not None for p in policy.obs_encoder.cnns["camera"].parameters())
    policy.eval()
    a = policy.predict_action(batch["obs"], num_steps=4)
    b = policy.predict_action(batch["obs"], num_steps=4)
    assert a.shape == (3, 16, 2) and torch.isfinite(a).all() and not torch.equal(a, b)


def test_diffusion_policy_full_size_unet_builds():
    cfg = PolicyConfig(obs_spec=LOWDIM_SPEC, action_dim=2, down_dims=(256, 512, 1024))
    n = sum(p.numel() for p in DiffusionPolicy(cfg).unet.parameters())
    assert 60e6 < n < 70e6


# ---------------------------------------------------------------------------------------------- data


def test_sequence_windows_pad_like_diffusion_policy(reaching_zarr):
    data, ends = data_lib.read_replay_buffer(str(reaching_zarr))
    ds = data_lib.SequenceDataset(data, ends, np.array([0]), ["agent_pos"], horizon=16, n_obs_steps=2, n_action_steps=8)
    length = int(ends[0])
    assert len(ds) == length - 16 + 1 + 1 + 7  # pad_before = 1, pad_after = 7
    first = ds[0]
    np.testing.assert_array_equal(first["obs"]["agent_pos"][0], first["obs"]["agent_pos"][1])  # repeated first step
    last = ds[len(ds) - 1]
    np.testing.assert_array_equal(last["action"][-1].numpy(), data["action"][length - 1])
    tr, va = data_lib.split_episodes(10, 0.2, seed=0)
    assert len(va) == 2 and not set(tr) & set(va) and len(tr) + len(va) == 10


def test_reader_refuses_a_broken_buffer(tmp_path):
    import zarr

    root = zarr.open(str(tmp_path / "bad.zarr"), mode="w")
    root["data/action"] = np.zeros((5, 2), np.float32)
    root["data/agent_pos"] = np.zeros((4, 2), np.float32)
    root["meta/episode_ends"] = np.array([5], np.int64)
    with pytest.raises(ValueError, match="agent_pos has 4 steps"):
        data_lib.read_replay_buffer(str(tmp_path / "bad.zarr"))


# ---------------------------------------------------------------------------------------------- CLI


def test_training_run_writes_metrics_plot_and_weights_only_checkpoint(tiny_run):
    rows = (tiny_run / "metrics.csv").read_text().splitlines()
    assert rows[0].split(",")[:5] == ["epoch", "step", "lr", "loss", "loss_dp"] and len(rows) == 6
    assert (tiny_run / "loss_curve.png").stat().st_size > 10_000
    state = torch.load(tiny_run / "checkpoints" / "latest.pt", weights_only=True)
    assert {"model", "ema", "optimizer", "lr_scheduler", "epoch", "step"} <= set(state)
    cfg = PolicyConfig.from_dict(json.loads((tiny_run / "config.json").read_text())["policy"])
    policy = DiffusionPolicy(cfg)
    policy.load_state_dict(state["ema"]["model"])  # round trip: config.json + state dict rebuild the model


@pytest.mark.slow
def test_resume_reproduces_an_uninterrupted_run(tmp_path, reaching_zarr):
    common = (
        "--data",
        str(reaching_zarr),
        "--algo",
        "dpag",
        "--epochs",
        "4",
        "--checkpoint-every",
        "2",
        "--val-every",
        "2",
        *TINY_TRAIN_ARGS[:-4],
    )
    full, part = tmp_path / "full", tmp_path / "part"
    run_cli("training.train", "--out", str(full), *common)
    part.mkdir()
    shutil.copy(full / "config.json", part / "config.json")
    (part / "checkpoints").mkdir()
    shutil.copy(full / "checkpoints" / "epoch_0002.pt", part / "checkpoints" / "latest.pt")
    (part / "metrics.csv").write_text("\n".join((full / "metrics.csv").read_text().splitlines()[:3]) + "\n")
    run_cli("training.train", "--out", str(part), "--data", str(reaching_zarr), "--resume")
    a = torch.load(full / "checkpoints" / "latest.pt", weights_only=True)
    b = torch.load(part / "checkpoints" / "latest.pt", weights_only=True)
    assert a["step"] == b["step"]
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], atol=0, rtol=0, msg=k)
        torch.testing.assert_close(a["ema"]["model"][k], b["ema"]["model"][k], atol=0, rtol=0, msg=k)


@pytest.mark.slow
def test_ddp_two_processes_finish_with_identical_weights(tmp_path, reaching_zarr):
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        "-m",
        "training.train",
        "--data",
        str(reaching_zarr),
        "--out",
        str(tmp_path / "ddp"),
        "--epochs",
        "2",
        *TINY_TRAIN_ARGS,
    ]
    proc = subprocess.run(
        cmd, cwd=REPO, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    digests = dict(line.split(" weights sha256 ") for line in proc.stdout.splitlines() if " weights sha256 " in line)
    assert set(digests) == {"rank 0", "rank 1"}, proc.stdout
    assert digests["rank 0"] == digests["rank 1"]
    assert json.loads((tmp_path / "ddp" / "config.json").read_text())["world_size"] == 2


# DP-AG's learning on a tiny set is tested in test_dpag_fidelity.py (loss falls, the observation still matters),
# at less than the cost this run would have with the double backward.
@pytest.mark.slow
@pytest.mark.parametrize("algo_args", [("--algo", "dp")], ids=["dp"])
def test_policy_overfits_a_tiny_dataset(tmp_path, algo_args):
    from devkit.datasets import write_reaching_zarr
    from training.train import main as train_main
    from training.train import validation_mse

    data = write_reaching_zarr(tmp_path / "eight.zarr", n_episodes=8)
    out = tmp_path / "run"
    # ~500 steps: the sampled chunks' MSE falls 20x (1,000 steps: 290x, at twice the cost); the high-noise steps
    # must be learnt precisely before sampled chunks land near the data
    train_main(
        [
            "--data",
            str(data),
            "--out",
            str(out),
            *algo_args,
            "--epochs",
            "60",
            "--val-ratio",
            "0",
            "--val-every",
            "60",
            "--val-batches",
            "1",
            "--batch-size",
            "32",
            "--lr",
            "3e-3",
            "--betas",
            "0.9",
            "0.999",
            "--warmup-steps",
            "10",
            "--down-dims",
            "16",
            "32",
            "64",
            "--lowdim-hidden",
            "64",
            "--checkpoint-every",
            "60",
        ]
    )
    final = float((out / "metrics.csv").read_text().splitlines()[-1].split(",")[8])
    # the same model at initialisation (train.py seeds before building it), scored the same way
    saved = json.loads((out / "config.json").read_text())
    torch.manual_seed(saved["train"]["seed"])
    untrained = DiffusionPolicy(PolicyConfig.from_dict(saved["policy"]))
    d, ends = data_lib.read_replay_buffer(str(data))
    untrained.set_normalizer(data_lib.normalizer_stats(d, untrained.cfg.obs_spec))
    ds = data_lib.SequenceDataset(d, ends, np.arange(len(ends)), list(untrained.cfg.obs_spec), 16, 2, 8)
    initial = validation_mse(untrained.eval(), ds, 32, 1, 10, "cpu")
    assert final < initial / 10, f"action MSE {initial:.4f} -> {final:.4f}"


def test_a_run_with_no_sampler_flags_exports_a_bundle_that_serves_ddim16(reaching_zarr, tmp_path):
    """The README's pipeline run as written (no recipe, no --num-inference-steps) serves at the measured best
    default: DDIM-16, not DDPM over every training step."""
    from server.bundle import read_bundle

    run_cli(
        "training.train",
        "--data",
        str(reaching_zarr),
        "--out",
        str(tmp_path / "run"),
        "--algo",
        "dp",
        "--epochs",
        "1",
        *TINY_TRAIN_ARGS,
    )
    run_cli("training.export", str(tmp_path / "run"), "--out", str(tmp_path / "models/reach/1"))
    bundle = read_bundle(tmp_path / "models/reach/1")
    assert (bundle.default_steps, bundle.num_train_timesteps) == (16, 100)
