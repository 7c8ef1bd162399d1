"""Actions learned relative to the robot's own position, and relative observation features ordered nearest first
(``PolicyConfig.action_relative_to``, ``obs_relative_order``, ``obs_relative_range``): training's units, the
bundle's decoding and the server's inpainting agree, and chunks leave in the robot's absolute units."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from server.bundle import BundleError, read_bundle, validate_meta
from server.runtime import OrtPolicy
from tests.conftest import TINY_TRAIN_ARGS, run_cli
from training import data as data_lib
from training.config import PolicyConfig
from training.export import load_policy
from training.model import DiffusionPolicy, relative_to

SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "goal": {"shape": [2], "dtype": "float32", "image": False},
}


def test_nearest_order_sorts_groups_by_the_newest_frames_distance_in_every_frame():
    x = torch.tensor([[[5.0, 0.0, 1.0, 0.0, 3.0, 0.0], [0.0, 0.0, 9.0, 0.0, 2.0, 0.0]]])  # (1, 2 frames, 3 groups)
    ref = torch.zeros(1, 2, 3)
    index = relative_to(x, ref, 2)
    nearest = relative_to(x, ref, 2, "nearest")
    torch.testing.assert_close(index, x)
    # newest frame distances 0, 9, 2 -> order (0, 2, 1), applied to the first frame too
    want = torch.tensor([[[5.0, 0.0, 3.0, 0.0, 1.0, 0.0], [0.0, 0.0, 2.0, 0.0, 9.0, 0.0]]])
    torch.testing.assert_close(nearest, want)
    with pytest.raises(ValueError, match="obs_relative_order"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, obs_relative_order="furthest")


def test_relative_range_fixes_the_scale_of_relative_features():
    data = {
        "goal": np.array([[1.0, 2.0], [3.0, 2.0]], np.float32),
        "agent_pos": np.array([[1.0, 1.0], [2.0, 0.0]], np.float32),
        "action": np.zeros((2, 2), np.float32),
    }
    rel = {"goal_minus_agent_pos": ("goal", "agent_pos", 2)}
    fixed = data_lib.normalizer_stats(data, SPEC, relative_features=rel, relative_range=0.04)
    assert fixed["goal_minus_agent_pos"] == {"scale": [25.0, 25.0], "offset": [0.0, 0.0]}
    limits = data_lib.normalizer_stats(data, SPEC, relative_features=rel)  # relative [[0, 1], [1, 2]]
    np.testing.assert_allclose(limits["goal_minus_agent_pos"]["scale"], [2.0, 2.0])


def test_relative_actions_have_per_row_stats_and_encode_decode_inversely(reaching_zarr):
    data, ends = data_lib.read_replay_buffer(str(reaching_zarr))
    windows = data_lib.SequenceDataset(data, ends, np.arange(len(ends)), list(SPEC), 16, 2, 8)
    stats = data_lib.action_relative_stats(windows, "agent_pos", 2)
    b = windows.batch(np.arange(len(windows)))
    rel = (b["action"] - b["obs"]["agent_pos"][:, -1:, :]).numpy().reshape(len(windows), -1)
    span = rel.max(0) - rel.min(0)
    np.testing.assert_allclose(stats["scale"], 2 / span, rtol=1e-5)  # each of the 16 x 2 entries its own range
    assert span[:2].max() < 0.5 * span[-2:].max()  # the first rows span less than the last: per-row matters
    cfg = PolicyConfig(obs_spec=SPEC, action_dim=2, down_dims=(16, 32, 64), action_relative_to="agent_pos")
    pol = DiffusionPolicy(cfg)
    pol.set_normalizer({**data_lib.normalizer_stats(data, SPEC), "action_relative": stats})
    x = pol.encode_action(b["action"][:5], {k: v[:5] for k, v in b["obs"].items()})
    assert float(x.abs().max()) <= 1.0 + 1e-5
    back = pol.decode_action(x, {k: v[:5] for k, v in b["obs"].items()})
    torch.testing.assert_close(back, b["action"][:5], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="action_relative_to 'ball' must be a low-dim observation key"):
        PolicyConfig(obs_spec=SPEC, action_dim=2, action_relative_to="ball")


@pytest.fixture(scope="module")
def relative_run(tmp_path_factory, reaching_zarr):
    out = tmp_path_factory.mktemp("runs") / "relative"
    run_cli(
        "training.train",
        "--data",
        str(reaching_zarr),
        "--out",
        str(out),
        "--algo",
        "dp",
        "--epochs",
        "2",
        "--num-inference-steps",
        "10",
        "--action-relative-to",
        "agent_pos",
        "--obs-relative",
        "goal=agent_pos:2",
        "--obs-relative-order",
        "nearest",
        "--obs-relative-range",
        "0.5",
        *TINY_TRAIN_ARGS,
    )
    bundle = tmp_path_factory.mktemp("models") / "relative" / "1"
    run_cli("training.export", str(out), "--out", str(bundle))
    return out, bundle


def test_a_relative_bundle_serves_absolute_chunks_equal_to_torch(relative_run):
    run, bundle = relative_run
    policy = load_policy(run)[0]
    meta = json.loads((bundle / "model.json").read_text())
    rel = meta["normalizer"]["action_relative"]
    assert rel["to"] == "agent_pos" and len(rel["scale"]) == 16 * 2
    ort = OrtPolicy(read_bundle(bundle), intra_op_threads=1)
    rng = np.random.default_rng(0)
    obs = {k: rng.uniform(-1, 1, (3, 2, 2)).astype(np.float32) for k in SPEC}
    noise = ort.noise([0, 1, 2], 10)
    got = ort.predict(obs, noise, 10)
    want = policy.predict_action({k: torch.from_numpy(v) for k, v in obs.items()}, torch.from_numpy(noise), 10)
    np.testing.assert_allclose(got, want.numpy(), atol=1e-4)
    # decoding by the bundle's own numbers: per row, then plus the newest agent_pos
    x = ort.predict(obs, noise, 10, normalized=True)
    scale, offset = (np.reshape(rel[k], (16, 2)) for k in ("scale", "offset"))
    np.testing.assert_allclose(got, (x - offset) / scale + obs["agent_pos"][:, -1:], atol=1e-5)
    assert np.abs(x).max() <= 1.0 + 1e-6  # the sampler clips in relative units
    # a prefix comes back exactly, and is inpainted in the relative units of each row
    prefix = obs["agent_pos"][0, -1] + np.array([[0.01, -0.02], [0.03, 0.0]], np.float32)
    chunk = ort.predict({k: v[:1] for k, v in obs.items()}, noise[:1], 10, prefixes=[prefix])
    np.testing.assert_array_equal(chunk[0, 1:3], prefix)
    known, mask = ort.inpainting([prefix], ort.reference({k: v[:1] for k, v in obs.items()}))
    full = np.zeros((1, 16, 2), np.float32)
    full[0, 1:3] = prefix
    enc = policy.encode_action(torch.from_numpy(full), {k: torch.from_numpy(v[:1]) for k, v in obs.items()}).numpy()
    np.testing.assert_allclose(known[0, 1:3], enc[0, 1:3], atol=1e-5)
    assert mask[0, 1:3].all() and not mask[0, 3:].any()


def test_validation_names_a_bad_action_relative_field(relative_run):
    _, bundle = relative_run
    meta = json.loads((bundle / "model.json").read_text())
    bad = json.loads(json.dumps(meta))
    bad["normalizer"]["action_relative"]["to"] = "nope"
    with pytest.raises(BundleError, match="normalizer.action_relative.to must name a low-dim key"):
        validate_meta(bad)
    bad = json.loads(json.dumps(meta))
    bad["normalizer"]["action_relative"]["scale"] = bad["normalizer"]["action_relative"]["scale"][:2]
    with pytest.raises(BundleError, match=r"action_relative.scale \(horizon x action_dim\) must be a list of 32"):
        validate_meta(bad)
