import math
import re

import numpy as np
import pytest
import torch

from experiments.spiral import SpiralRun
from experiments.spiral import __main__ as spiral_cli
from experiments.spiral import next_step as spiral


@pytest.fixture(scope="module")
def data():
    return spiral.make_spirals(n_spirals=200, n_points=100, seed=3)


def test_dataset_shapes_and_dtypes(data):
    assert data["t"].shape == (200, 100)
    assert data["clean"].shape == data["obs"].shape == (200, 100, 2)
    assert data["sigma"].shape == data["omega"].shape == data["direction"].shape == (200,)
    assert data["obs"].dtype == np.float32 and data["clean"].dtype == np.float32
    assert np.isfinite(data["obs"]).all()


def test_times_irregular_strictly_increasing(data):
    gaps = np.diff(data["t"], axis=1)
    assert (gaps > 0).all()
    np.testing.assert_allclose(data["t"][:, 0], 0.0)
    np.testing.assert_allclose(data["t"][:, -1], 1.0, atol=1e-6)
    # irregular: gaps within a spiral differ a lot, and the grids differ between spirals
    assert (gaps.max(1) / gaps.min(1) > 3).all()
    assert not np.allclose(data["t"][0], data["t"][1])


def test_half_clockwise_half_counterclockwise(data):
    d = data["direction"]
    assert set(np.unique(d)) == {-1, 1} and (d == 1).sum() == (d == -1).sum() == 100
    # the sign of the mean angular increment of the clean spiral matches the label
    c = data["clean"]
    cross = c[:, :-1, 0] * c[:, 1:, 1] - c[:, :-1, 1] * c[:, 1:, 0]
    assert (np.sign(cross.mean(1)) == d).all()
    # angular velocities are assigned per spiral, and the radius grows
    assert np.unique(data["omega"]).size == 200
    r = np.linalg.norm(c, axis=-1)
    assert (np.diff(r, axis=1) > 0).all()


def test_noise_levels_in_range(data):
    s = data["sigma"]
    assert s.min() >= 0.02 and s.max() <= 0.1 and s.max() - s.min() > 0.05
    # the empirical per-spiral noise std matches the drawn sigma
    emp = (data["obs"] - data["clean"]).reshape(200, -1).std(1)
    np.testing.assert_allclose(emp, s, rtol=0.25)


def test_make_spirals_rejects_odd_count():
    with pytest.raises(ValueError, match="n_spirals"):
        spiral.make_spirals(n_spirals=7)


def test_sequence_targets_are_next_points(data):
    seq = spiral.sequence_tensors(data)
    assert seq["inputs"].shape == (200, 99, 4)
    np.testing.assert_array_equal(seq["inputs"][:, :, :2].numpy(), data["obs"][:, :-1])
    np.testing.assert_array_equal(seq["target_clean"].numpy(), data["clean"][:, 1:])
    np.testing.assert_array_equal(seq["target_noisy"].numpy(), data["obs"][:, 1:])
    dt_next = seq["inputs"][:, :, 3].numpy()
    np.testing.assert_allclose(dt_next, np.diff(data["t"], axis=1) * 99, rtol=1e-5)
    np.testing.assert_allclose(seq["inputs"][:, 1:, 2].numpy(), dt_next[:, :-1])


def test_vjp_term_matches_full_jacobian():
    torch.manual_seed(0)
    model = spiral.VJPFlow().double()
    z = torch.randn(5, spiral.HIDDEN, dtype=torch.float64)
    vjp = spiral.vjp_term(model.head, z, create_graph=True)
    for i in range(z.shape[0]):
        jac = torch.autograd.functional.jacobian(model.head, z[i])  # (2, HIDDEN)
        expected = jac.T @ model.head(z[i])
        torch.testing.assert_close(vjp[i], expected.detach(), atol=1e-5, rtol=0)
    assert vjp.abs().max() > 1e-3  # not trivially zero


def test_vjp_latent_update_and_kl_trainable():
    torch.manual_seed(1)
    model = spiral.VJPFlow(gamma=0.5)
    model.train()
    z = torch.randn(4, 7, spiral.HIDDEN)
    z_tilde, kl = model.evolve(z)
    mu, logvar = model.mu(z), model.logvar(z)
    expected = mu + 0.5 * torch.exp(0.5 * logvar) * spiral.vjp_term(model.head, z, create_graph=False)
    torch.testing.assert_close(z_tilde, expected, atol=1e-6, rtol=1e-5)
    expected_kl = 0.5 * (logvar.exp() + (mu - z) ** 2 - 1 - logvar).sum(-1).mean()
    torch.testing.assert_close(kl, expected_kl)
    # create_graph=True in training: the head's weights get gradient through the Jacobian inside z~
    model.zero_grad()
    z_tilde.pow(2).sum().backward()
    assert model.head[0].weight.grad.abs().sum() > 0


def test_tiny_end_to_end_run(tmp_path, capsys):
    threads = torch.get_num_threads()
    try:
        results = spiral_cli.main(
            [
                "--protocol",
                "next-step",
                "--n-spirals",
                "20",
                "--n-points",
                "12",
                "--seeds",
                "2",
                "--epochs",
                "2",
                "--out",
                str(tmp_path),
                "--no-progress",
            ]
        )
    finally:
        torch.set_num_threads(threads)  # main() sets 1 thread; leave the rest of the suite as it was
    out = capsys.readouterr().out
    png = tmp_path / "spiral.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "results.json").exists()
    assert len(results["base"]) == len(results["vjp"]) == 2
    assert all(math.isfinite(v) and v > 0 for v in results["base"] + results["vjp"])
    for name in ("Base Flow", "VJP-Guided Flow"):
        row = re.search(rf"^{name}\s+(\S+)\s+(\S+)", out, re.M)
        assert row and all(math.isfinite(float(x)) for x in row.groups())
    assert re.search(r"Relative improvement 1 - VJP/Base: -?\d+\.\d%", out)


def test_paper_protocol_data_and_a_tiny_run(tmp_path):
    from experiments.spiral import paper as sp

    d = sp.chen_spirals(20, seed=1)
    assert d["t"].shape == (20, sp.N_POINTS) and d["obs"].shape == (20, sp.N_POINTS, 2)
    assert (np.diff(d["t"], axis=1) > 0).all() and (d["t"][:, 0] == 0).all()  # sorted irregular times from 0
    assert d["cw"].sum() == 10  # half clockwise
    assert np.all((d["sigma"] >= 0.02) & (d["sigma"] <= 0.1))
    ccw = d["clean"][~d["cw"]]  # counter-clockwise spirals are centred at (+5, 0) with r = 0.3 theta <= 0.3 * 6 pi
    assert np.all(np.linalg.norm(ccw - [5.0, 0.0], axis=-1) <= 0.3 * 6 * np.pi + 1e-4)
    res = sp.run(SpiralRun(seeds=1, epochs=2, n_spirals=40, progress=False), out=str(tmp_path))
    for key in ("base", "vjp"):
        r = res[key][0]
        assert all(np.isfinite(v) for v in r.values()) and r["all_clean"] < 5.0
    assert (tmp_path / "results_paper.json").exists()


def test_vjp_flow_noise_only_in_training():
    from experiments.spiral import paper as sp

    torch.manual_seed(0)
    m = sp.Flow(vjp=True)
    x, dt_obs, dt_q = torch.randn(3, 50, 2), torch.rand(3, 50), torch.rand(3, 99)
    m.eval()
    with torch.no_grad():
        assert torch.equal(m(x, dt_obs, dt_q), m(x, dt_obs, dt_q))  # xi = 0 at evaluation: deterministic
    m.train()
    assert not torch.equal(m(x, dt_obs, dt_q), m(x, dt_obs, dt_q))  # xi ~ N(0, I) in training


def test_state_diffusion_runs_away_and_the_constant_one_does_not():
    """softplus(Linear(z)) noise grows the latent that sets it: the VJP flow's collapse, seen at initialisation."""
    from experiments.spiral import paper as sp

    d = sp.chen_spirals(40, 0)
    mean, std = d["obs"].reshape(-1, 2).mean(0), d["obs"].reshape(-1, 2).std(0)
    t = sp.tensors(d, mean, std, float(np.diff(d["t"], axis=1).mean()))
    last_norm = {}
    for diffusion in sp.DIFFUSIONS:
        torch.manual_seed(0)
        m = sp.Flow(vjp=True, diffusion=diffusion)
        seen = []
        sigma = m.sigma
        m.sigma = lambda z, sigma=sigma, seen=seen: (seen.append(float(z.norm(dim=1).mean())), sigma(z))[1]
        m.train()
        with torch.no_grad():  # the VJP re-enables autograd locally
            m(t["x_obs"], t["dt_obs"], t["dt_query"])
        last_norm[diffusion] = seen[-1]
    assert last_norm["state"] > 100 * last_norm["constant"], last_norm
    m = sp.Flow(vjp=True)
    assert torch.allclose(m.sigma(torch.zeros(2, sp.HIDDEN)), torch.tensor(np.exp(-2.0), dtype=torch.float32))
    with pytest.raises(ValueError, match="diffusion"):
        sp.Flow(vjp=True, diffusion="softplus")


def test_train_epoch_clips_the_gradient_norm_it_steps_with():
    from experiments.spiral import paper as sp

    class RecordingSGD(torch.optim.SGD):
        def __init__(self, params):
            self.params_list = list(params)
            super().__init__(self.params_list, lr=0.0)
            self.norms = []

        def step(self, closure=None):
            self.norms.append(float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in self.params_list]))))
            return super().step(closure)

    d_train, _, _ = sp.split(40, 0)
    for clip in (0.0, 0.05):
        torch.manual_seed(0)
        model = sp.Flow(vjp=True)
        opt = RecordingSGD(model.parameters())
        sp.train_epoch(model, opt, d_train, torch.Generator().manual_seed(0), 8, clip)
        if clip:
            assert max(opt.norms) <= clip * (1 + 1e-4), opt.norms
        else:
            assert max(opt.norms) > 0.05, opt.norms  # unclipped, the same steps exceed the bound
