"""The recipe knobs: identity low-dim conditioning, observation noise in training, relative features, the widened
normaliser, the sampler's eps scale (in torch and baked into the exported graph), recipe files as CLI defaults, and
the device choice."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from training import diffusion
from training import train as train_cli
from training.config import PolicyConfig
from training.data import normalizer_stats
from training.export import export, export_onnx, load_policy
from training.model import DiffusionPolicy, limits_stats

SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "goal": {"shape": [2], "dtype": "float32", "image": False},
}


def test_identity_lowdim_encoder_conditions_on_the_normalised_values():
    torch.manual_seed(0)
    pol = DiffusionPolicy(PolicyConfig(obs_spec=SPEC, action_dim=2, down_dims=(16, 32, 64), lowdim_encoder="identity"))
    pol.set_normalizer({k: {"scale": [2.0, 2.0], "offset": [0.0, 1.0]} for k in ("action", *SPEC)})
    obs = {"agent_pos": torch.tensor([[[1.0, 2.0], [3.0, 4.0]]]), "goal": torch.tensor([[[0.0, 0.5], [0.5, 0.0]]])}
    cond = pol.global_cond(obs)
    np.testing.assert_allclose(cond.numpy(), [[2, 5, 0, 2, 6, 9, 1, 1]])  # per step: agent_pos then goal, scaled
    assert pol.obs_encoder.feature_dim == 4 and not list(pol.obs_encoder.mlp.parameters())
    batch = {"obs": {k: v.repeat(2, 1, 1) for k, v in obs.items()}, "action": torch.zeros(2, 16, 2)}
    loss, terms = pol(batch)  # DP-AG: the VJP w.r.t. features that have no weights upstream
    assert torch.isfinite(loss) and "loss_cont" in terms
    with pytest.raises(ValueError, match="lowdim_encoder"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, lowdim_encoder="cnn")


def test_obs_noise_perturbs_only_its_key_and_only_in_training():
    torch.manual_seed(0)
    pol = DiffusionPolicy(
        PolicyConfig(
            obs_spec=SPEC, action_dim=2, down_dims=(16, 32, 64), lowdim_encoder="identity", obs_noise={"agent_pos": 0.5}
        )
    )
    pol.set_normalizer({k: {"scale": [1.0, 1.0], "offset": [0.0, 0.0]} for k in ("action", *SPEC)})
    obs = {k: torch.zeros(4000, 2, 2) for k in SPEC}
    noisy = pol.obs_encoder.train()(obs)  # per step: agent_pos (2), goal (2)
    assert torch.all(noisy[..., 2:] == 0)
    assert abs(float(noisy[..., :2].std()) - 0.5) < 0.02 and abs(float(noisy[..., :2].mean())) < 0.02
    assert abs(float(torch.corrcoef(noisy[:, :, 0].T)[0, 1])) < 0.1  # each observation step drawn afresh
    assert torch.all(pol.obs_encoder.eval()(obs) == 0)  # inference (and so the exported graph) sees it clean
    with pytest.raises(ValueError, match="obs_noise key 'ball'"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, obs_noise={"ball": 0.1})
    with pytest.raises(ValueError, match="finite std"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, obs_noise={"goal": -1.0})
    a = train_cli.parse_args(["--data", "x.zarr", "--out", "o", "--obs-noise", "agent_pos=0.004", "goal=0"])
    assert train_cli.build_configs(a, SPEC, 2)[0].obs_noise == {"agent_pos": 0.004, "goal": 0.0}
    with pytest.raises(SystemExit, match="expected KEY=NUMBER, got 'agent_pos'"):
        train_cli.build_configs(
            train_cli.parse_args(["--data", "x", "--out", "o", "--obs-noise", "agent_pos"]), SPEC, 2
        )


def test_relative_features_condition_on_a_key_minus_its_reference():
    spec = {
        "candies": {"shape": [4], "dtype": "float32", "image": False},
        "ee_pos": {"shape": [3], "dtype": "float32", "image": False},
    }
    cfg = PolicyConfig(
        obs_spec=spec,
        action_dim=2,
        down_dims=(16, 32, 64),
        lowdim_encoder="identity",
        obs_relative={"candies": ["ee_pos", 2]},
    )
    data = {
        "candies": np.array([[1.0, 2.0, 3.0, 4.0], [3.0, 2.0, 5.0, 0.0]], np.float32),
        "ee_pos": np.array([[1.0, 1.0, 9.0], [2.0, 0.0, 9.0]], np.float32),
        "action": np.zeros((2, 2), np.float32),
    }
    stats = normalizer_stats(data, spec, relative_features=cfg.relative_features)
    # relative: [[0, 1, 2, 3], [1, 2, 3, 0]] -> ranges [0, 1], [1, 2], [2, 3], [0, 3]
    np.testing.assert_allclose(stats["candies_minus_ee_pos"]["scale"], [2, 2, 2, 2 / 3], rtol=1e-6)
    pol = DiffusionPolicy(cfg)
    pol.set_normalizer(stats)
    cond = pol.eval().global_cond({k: torch.from_numpy(data[k][None]) for k in spec})  # 2 steps: the 2 rows
    rel = np.array([[0.0, 1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 0.0]])
    want_rel = rel * np.array([2, 2, 2, 2 / 3]) + np.array(stats["candies_minus_ee_pos"]["offset"])
    np.testing.assert_allclose(cond.numpy().reshape(2, -1)[:, -4:], want_rel, atol=1e-5)  # after candies, ee_pos
    assert set(pol.normalizer_stats()["obs"]) == {"candies", "ee_pos"}  # the bundle names observation keys only
    with pytest.raises(ValueError, match="m=3 must divide candies's 4"):
        PolicyConfig(obs_spec=spec, action_dim=2, obs_relative={"candies": ["ee_pos", 3]})
    with pytest.raises(ValueError, match="both must be low-dim observation keys"):
        PolicyConfig(obs_spec=spec, action_dim=2, obs_relative={"candies": ["ball", 2]})
    a = train_cli.parse_args(["--data", "x", "--out", "o", "--obs-relative", "candies=ee_pos:2"])
    assert train_cli.build_configs(a, spec, 2)[0].obs_relative == {"candies": ["ee_pos", 2]}
    with pytest.raises(SystemExit, match="expected KEY=REF:M"):
        train_cli.build_configs(
            train_cli.parse_args(["--data", "x", "--out", "o", "--obs-relative", "candies"]), spec, 2
        )


def test_export_leaves_a_policy_with_training_only_noise_in_eval_mode(tmp_path):
    torch.manual_seed(0)
    pol = DiffusionPolicy(
        PolicyConfig(obs_spec=SPEC, action_dim=2, down_dims=(16, 32, 64), obs_noise={"agent_pos": 0.5})
    )
    pol.set_normalizer({k: {"scale": [1.0, 1.0], "offset": [0.0, 0.0]} for k in ("action", *SPEC)})
    export_onnx(pol.eval(), tmp_path)  # torch.onnx.export restores the wrapper's mode, a fresh module's is training
    assert not any(m.training for m in pol.modules())  # else the parity check that follows compares noisy torch


def test_min_range_widens_only_narrow_dimensions_about_their_centre():
    x = np.stack([np.linspace(0.0, 0.004, 50), np.linspace(-0.1, 0.1, 50)], axis=1)
    plain, wide = limits_stats(x), limits_stats(x, min_range=0.05)

    def norm(st):
        return x * np.asarray(st["scale"]) + np.asarray(st["offset"])

    assert np.allclose(norm(plain)[:, 0].min(), -1) and np.allclose(norm(plain)[:, 0].max(), 1)  # 4 mm -> [-1, 1]
    np.testing.assert_allclose([norm(wide)[:, 0].min(), norm(wide)[:, 0].max()], [-0.08, 0.08], atol=1e-6)
    np.testing.assert_allclose(norm(wide)[:, 1], norm(plain)[:, 1])  # 20 cm range untouched


def test_sample_eps_scale_multiplies_the_predicted_noise():
    torch.manual_seed(0)
    cfg = dict(obs_spec=SPEC, action_dim=2, down_dims=(16, 32, 64))
    base = DiffusionPolicy(PolicyConfig(**cfg)).eval()
    scaled = DiffusionPolicy(PolicyConfig(**cfg, sample_eps_scale=2.5)).eval()
    scaled.load_state_dict(base.state_dict())
    obs = {k: torch.randn(3, 2, 2) for k in SPEC}
    noise = torch.randn(3, 1, 16, 2)
    got = scaled.predict_action(obs, noise=noise, num_steps=8, normalized=True)
    cond = base.global_cond(obs)
    ac = base.alphas_cumprod.double().numpy()
    want = diffusion.sample(lambda x, t: 2.5 * base.unet(x, t, cond), noise, 8, ac, 1.0)
    torch.testing.assert_close(got, want)
    assert not torch.allclose(got, base.predict_action(obs, noise=noise, num_steps=8, normalized=True))
    with pytest.raises(ValueError, match="sample_eps_scale"):
        PolicyConfig(**cfg, sample_eps_scale=0.0)


def test_export_bakes_the_eps_scale_into_the_graph_and_passes_parity(tiny_run, tmp_path):
    rows = export(tiny_run, tmp_path / "tiny" / "1", sample_eps_scale=2.5)
    assert max(r["max_abs_diff"] for r in rows) < 1e-4  # torch (scaled) == ORT (baked in)
    plain = export(tiny_run, tmp_path / "tiny" / "2")
    assert max(r["max_abs_diff"] for r in plain) < 1e-4
    assert load_policy(tiny_run, sample_eps_scale=2.5)[0].cfg.sample_eps_scale == 2.5
    assert load_policy(tiny_run)[0].cfg.sample_eps_scale == 1.0


def test_recipe_flags_are_defaults_that_explicit_flags_override(tmp_path):
    recipe = tmp_path / "r.json"
    recipe.write_text(
        json.dumps({"flags": {"down_dims": [8, 16, 32], "lr": 3e-4, "epochs": 7, "lowdim_encoder": "identity"}})
    )
    a = train_cli.parse_args(["--data", "x.zarr", "--out", "o", "--recipe", str(recipe), "--epochs", "9"])
    assert a.down_dims == [8, 16, 32] and a.lr == 3e-4 and a.epochs == 9 and a.lowdim_encoder == "identity"
    with pytest.raises(SystemExit, match="no recipe 'nope'"):
        train_cli.parse_args(["--data", "x.zarr", "--out", "o", "--recipe", "nope"])
    recipe.write_text(json.dumps({"flags": {"crop": [8, 8], "lr": 1e-3}}))  # a name that is no field
    with pytest.raises(SystemExit, match=r"\['crop'\] name no field"):
        train_cli.parse_args(["--data", "x.zarr", "--out", "o", "--recipe", str(recipe)])
    import sim_robot

    for shipped in sorted(train_cli.RECIPES.glob("*.json")):  # every shipped recipe builds for its task's obs
        a = train_cli.parse_args(["--data", "x.zarr", "--out", "o", "--recipe", shipped.stem])
        keys = a.obs_keys.split(",") if a.obs_keys else None
        env = sim_robot.make(a.task, images=True)
        spec = {k: s for k, s in env.obs_spec.items() if keys is None or k in keys}
        assert keys is None or sorted(keys) == sorted(spec), (shipped.stem, keys, sorted(env.obs_spec))
        train_cli.build_configs(a, spec, env.action_dim)
        env.close()


def test_every_config_field_is_a_flag_with_its_documented_default(capsys):
    import dataclasses

    from training.config import TrainConfig

    with pytest.raises(SystemExit):
        train_cli.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    fields = [f for f in dataclasses.fields(PolicyConfig) if f.name not in train_cli.NOT_FLAGS]
    fields += [f for f in dataclasses.fields(TrainConfig) if f.name != "extra"]
    for f in fields:
        assert f"--{f.name.replace('_', '-')}" in text, f.name
    assert "actions predicted per chunk (default: 16)" in text  # the field's comment is its help
    a = train_cli.parse_args(["--data", "x", "--out", "o", "--crop-shape", "40", "40", "--kl-stop-prior-grad"])
    p, _ = train_cli.build_configs(a, SPEC, 2)
    assert p.crop_shape == (40, 40) and p.kl_stop_prior_grad is True
    assert train_cli.build_configs(train_cli.parse_args(["--data", "x", "--out", "o"]), SPEC, 2)[0] == PolicyConfig(
        obs_spec=SPEC, action_dim=2
    )  # no flag given: the dataclass's own defaults


def test_device_defaults_to_cuda_when_available(monkeypatch):
    args = ["--data", "x.zarr", "--out", "o"]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert train_cli.parse_args(args).device == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert train_cli.parse_args(args).device == "cpu"


def test_reader_refuses_an_object_array_before_decoding_it(tmp_path):
    import numcodecs
    import zarr

    from training import data as data_lib

    root = zarr.open(str(tmp_path / "pickled.zarr"), mode="w")
    root["data/action"] = np.zeros((3, 2), np.float32)
    root.create_dataset("data/agent_pos", shape=(3,), dtype=object, object_codec=numcodecs.Pickle())
    root["meta/episode_ends"] = np.array([3], np.int64)
    with pytest.raises(ValueError, match=r"data/agent_pos has dtype object.*only numeric"):
        data_lib.read_replay_buffer(str(tmp_path / "pickled.zarr"))


def test_export_sets_the_bundles_rows_per_chunk(tiny_run, tmp_path):
    export(tiny_run, tmp_path / "tiny" / "1", n_action_steps=2)
    meta = json.loads((tmp_path / "tiny" / "1" / "model.json").read_text())
    assert meta["n_action_steps"] == 2 and load_policy(tiny_run)[0].cfg.n_action_steps == 8
    with pytest.raises(SystemExit, match=r"--n-action-steps 16 must be in .* = \[1, 15\]"):
        export(tiny_run, tmp_path / "tiny" / "2", n_action_steps=16)
    assert not (tmp_path / "tiny" / "2").exists()
