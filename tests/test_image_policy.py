"""The CPU image configuration: a narrower ResNet-18 with its structure kept, one encoder shared by the cameras,
crops on uint8, and an image recipe that collects, trains and exports without any privileged object state."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import run_cli

from training.config import PolicyConfig
from training.model import DiffusionPolicy, ResNet18Encoder, crop
from training.train import recipe_flags

TWO_CAMERAS = {
    "ee_pos": {"shape": [3], "dtype": "float32", "image": False},
    "scene_image": {"shape": [32, 32, 3], "dtype": "uint8", "image": True},
    "wrist_image": {"shape": [32, 32, 3], "dtype": "uint8", "image": True},
}


def two_camera_policy(**kw) -> DiffusionPolicy:
    torch.manual_seed(0)
    cfg = PolicyConfig(obs_spec=TWO_CAMERAS, action_dim=3, algo="dp", down_dims=(16, 32, 64), crop_shape=(28, 28), **kw)
    return DiffusionPolicy(cfg).eval()


def camera_obs() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "ee_pos": torch.randn(2, 2, 3, generator=g),
        "scene_image": torch.randint(0, 256, (2, 2, 32, 32, 3), dtype=torch.uint8, generator=g),
        "wrist_image": torch.randint(0, 256, (2, 2, 32, 32, 3), dtype=torch.uint8, generator=g),
    }


def test_width_multiplier_narrows_every_stage_and_keeps_the_blocks():
    full, quarter = ResNet18Encoder((56, 56), 32, 64), ResNet18Encoder((56, 56), 32, 64, width=0.25)
    convs = lambda m: [c for c in m.modules() if isinstance(c, torch.nn.Conv2d)]  # noqa: E731
    assert len(convs(full)) == len(convs(quarter)) == 21  # the stem, 8 basic blocks, 3 downsampling shortcuts
    assert [c.out_channels for c in convs(full)] == [4 * c.out_channels for c in convs(quarter)][:-1] + [32]
    x = torch.randn(2, 3, 56, 56)
    assert quarter(x).shape == full(x).shape == (2, 64)
    with pytest.raises(ValueError, match="image_width"):
        PolicyConfig(obs_spec=TWO_CAMERAS, action_dim=3, image_width=0.1)


def test_one_shared_encoder_sees_both_cameras():
    shared = two_camera_policy(image_width=0.25, share_image_encoder=True)
    separate = two_camera_policy(image_width=0.25)
    assert list(shared.obs_encoder.cnns) == ["scene_image"]
    assert list(separate.obs_encoder.cnns) == ["scene_image", "wrist_image"]
    assert shared.obs_encoder.feature_dim == separate.obs_encoder.feature_dim
    enc, obs = shared.obs_encoder, camera_obs()
    with torch.no_grad():
        cnn = enc.cnns["scene_image"]
        for i, k in enumerate(("scene_image", "wrist_image")):  # (B, T, 64 low-dim + 64 scene + 64 wrist)
            torch.testing.assert_close(
                enc(obs)[..., 64 * (i + 1) : 64 * (i + 2)], cnn(enc._image(obs[k])).reshape(2, 2, 64)
            )
    with pytest.raises(ValueError, match="one shape"):
        spec = {**TWO_CAMERAS, "wrist_image": {"shape": [40, 40, 3], "dtype": "uint8", "image": True}}
        PolicyConfig(obs_spec=spec, action_dim=3, share_image_encoder=True)


def test_crop_on_uint8_equals_crop_after_normalising():
    x = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
    torch.manual_seed(3)
    a = crop(x, (28, 28), random=True).float() / 127.5 - 1.0
    torch.manual_seed(3)
    b = crop(x.float() / 127.5 - 1.0, (28, 28), random=True)
    torch.testing.assert_close(a, b)
    assert crop(x, (28, 28), random=False).dtype == torch.uint8


@pytest.mark.slow
def test_image_recipe_collects_trains_and_exports_without_privileged_state(tmp_path):
    data, run, bundle = tmp_path / "rgb.zarr", tmp_path / "run", tmp_path / "models" / "peg_rgb" / "1"
    run_cli(
        "sim_robot.collect", "--task", "peg_in_hole", "--episodes", "2", "--out", str(data), "--images",
        "--image-size", "32",
    )  # fmt: skip
    run_cli(
        "training.train", "--data", str(data), "--out", str(run), "--recipe", "peg_in_hole_rgb", "--epochs", "1",
        "--crop-shape", "28", "28", "--val-every", "1",
    )  # fmt: skip
    cfg = json.loads((run / "config.json").read_text())["policy"]
    assert cfg["image_width"] == 0.25 and cfg["share_image_encoder"] is True
    run_cli("training.export", str(run), "--out", str(bundle))  # fails unless ONNX and torch agree within 1e-4
    spec = json.loads((bundle / "model.json").read_text())["obs_spec"]
    assert sorted(spec) == ["ee_pos", "ft", "scene_image", "wrist_image"]
    assert spec["scene_image"]["shape"] == [32, 32, 3] and "hole_est" not in spec
    flags = recipe_flags("peg_in_hole_rgb")
    assert set(flags["obs_keys"].split(",")) == set(spec)
    assert np.isfinite(float(open(run / "metrics.csv").read().splitlines()[-1].split(",")[8]))


def test_the_robot_sends_only_the_keys_its_model_reads():
    import sim_robot
    from sim_robot.run import ModelObservations

    env = ModelObservations(sim_robot.make("peg_in_hole"), ["ee_pos", "ft"])
    obs, _ = env.reset(seed=1000)
    assert sorted(obs) == sorted(env.obs_spec) == ["ee_pos", "ft"]  # no hole_est: the policy never reads it
    obs, *_ = env.step(obs["ee_pos"])
    assert sorted(obs) == ["ee_pos", "ft"] and env.action_dim == 3
    env.close()
