"""Demonstrations on disk (DESIGN.md section 1), rendering, and the CLI entry points."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

import sim_robot
from client.protocol import ModelInfo, ObsSpec
from sim_robot.collect import (
    DART_RHO,
    DartPerturbation,
    collect,
    collect_dagger,
    dagger_episode,
    expert_episode,
    read_episodes,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def peg_zarr(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "peg.zarr"
    summary = collect("peg_in_hole", 2, str(out), images=True, seed=0, progress=False)
    return out, summary


def test_zarr_has_diffusion_policy_layout(peg_zarr):
    out, summary = peg_zarr
    root = zarr.open(str(out), mode="r")
    assert set(root.group_keys()) == {"data", "meta"}
    ends = root["meta/episode_ends"][:]
    assert ends.dtype == np.int64 and len(ends) == 2 and np.all(np.diff(ends) > 0)
    total = int(ends[-1])
    env = sim_robot.make("peg_in_hole", images=True)
    assert set(root["data"].array_keys()) == set(env.obs_spec) | {"action"}
    for key, spec in env.obs_spec.items():
        arr = root["data"][key]
        assert arr.shape == (total, *spec["shape"]) and arr.dtype == np.dtype(spec["dtype"])
    act = root["data/action"]
    assert act.shape == (total, 3) and act.dtype == np.float32
    assert root["data/scene_image"].dtype == np.uint8
    assert root.attrs["task"] == "peg_in_hole" and root.attrs["obs_spec"] == env.obs_spec
    assert summary["episodes"] >= 2 and summary["success_rate"][0] > 0


def test_zarr_steps_replay_the_recorded_episode(peg_zarr):
    """Step t holds the observation the expert saw and the action it took: replaying reproduces it."""
    out, _ = peg_zarr
    root = zarr.open(str(out), mode="r")
    ends = root["meta/episode_ends"][:]
    env = sim_robot.make("peg_in_hole")
    obs, _ = env.reset(seed=0)
    acts = root["data/action"][: ends[0]]
    ee = root["data/ee_pos"][: ends[0]]
    for t, a in enumerate(acts):
        np.testing.assert_allclose(obs["ee_pos"], ee[t], atol=1e-6)
        obs, _, term, trunc, _ = env.step(a)
    assert term  # the kept episode succeeded on its last step


def test_training_reader_loads_the_demos(peg_zarr):
    from training.data import SequenceDataset, infer_obs_spec, read_replay_buffer

    out, _ = peg_zarr
    data, ends = read_replay_buffer(str(out))
    spec = infer_obs_spec(data)
    assert spec == sim_robot.make("peg_in_hole", images=True).obs_spec
    ds = SequenceDataset(data, ends, np.arange(len(ends)), list(spec), horizon=16, n_obs_steps=2, n_action_steps=8)
    item = ds[0]
    assert tuple(item["obs"]["wrist_image"].shape) == (2, 96, 96, 3)
    assert tuple(item["action"].shape) == (16, 3)


def test_dart_perturbation_has_its_std_and_correlation():
    p = DartPerturbation(0.003, 2, seed=4)
    xs = np.array([p(np.zeros(2, np.float32)) for _ in range(20_000)], dtype=np.float64)
    assert np.allclose(xs.std(axis=0), 0.003, rtol=0.1)
    lag1 = [np.corrcoef(xs[:-1, d], xs[1:, d])[0, 1] for d in range(2)]
    assert np.allclose(lag1, DART_RHO, atol=0.03)


@pytest.mark.slow  # two expert episodes
def test_dart_records_the_experts_action_and_executes_the_perturbed_one():
    """With DART the robot leaves the expert's path, and each recorded action is what the expert itself commands
    from the state it saw: a fresh expert replayed on the recorded observations gives the same actions."""
    env = sim_robot.make("candy_push")
    seed = 3
    obs, acts, _ = expert_episode(env, seed, dart_std=0.003)
    plain_obs, _, _ = expert_episode(env, seed)
    n = min(len(acts), len(plain_obs["ee_pos"]))
    drift = np.linalg.norm(np.asarray(obs["ee_pos"][:n]) - np.asarray(plain_obs["ee_pos"][:n]), axis=1)
    assert drift.max() > 0.003
    expert = env.make_expert(seed)
    replayed = [expert.act({k: obs[k][t] for k in obs}) for t in range(len(acts))]
    np.testing.assert_array_equal(np.asarray(replayed, np.float32), np.asarray(acts))
    env.close()


class HoldPolicy:
    """A chunk policy that commands the robot's current position (x, y) for every row: it never moves."""

    def __init__(self, env):
        spec = {k: ObsSpec(tuple(v["shape"]), v["dtype"], v["image"]) for k, v in env.obs_spec.items()}
        self.info = ModelInfo("hold", "1", spec, n_obs_steps=2, n_action_steps=8, horizon=16, action_dim=env.action_dim)
        self.calls = 0

    def model_info(self) -> ModelInfo:
        return self.info

    def predict(self, obs: dict, seed: int | None = None) -> np.ndarray:
        self.calls += 1
        assert all(len(v) == self.info.n_obs_steps for v in obs.values())
        return np.repeat(obs["ee_pos"][-1:, :2], self.info.horizon, axis=0).astype(np.float32)


def test_dagger_records_the_experts_labels_on_the_states_the_policy_reaches():
    env = sim_robot.make("candy_push", time_limit=10.0)
    policy = HoldPolicy(env)
    obs, acts, m = dagger_episode(env, 5, policy, policy.info, beta=0.0)
    ee = np.asarray(obs["ee_pos"])
    assert len(acts) == len(ee) == 100 and not m["success"]
    assert policy.calls == 100 // policy.info.n_action_steps + 1  # one chunk per 8 ticks
    assert np.abs(ee - ee[0]).max() < 0.003  # the policy held the arm where it started
    expert = env.make_expert(5)
    replayed = [expert.act({k: obs[k][t] for k in obs}) for t in range(len(acts))]
    np.testing.assert_array_equal(np.asarray(replayed, np.float32), np.asarray(acts))
    assert np.linalg.norm(np.asarray(acts) - ee[:, :2], axis=1).mean() > 0.005  # the labels ask it to move
    env.close()


@pytest.mark.slow  # one expert and two DAgger episodes
def test_collect_dagger_aggregates_after_the_demonstrations_and_extends_seeds_tried(tmp_path):
    demos, out = str(tmp_path / "demos.zarr"), str(tmp_path / "agg.zarr")
    collect("candy_push", 1, demos, seed=0, progress=False)
    base, base_attrs = read_episodes(demos)
    policy = HoldPolicy(sim_robot.make("candy_push"))
    summary = collect_dagger("candy_push", 2, out, policy, demos, beta=0.5, progress=False)
    episodes, attrs = read_episodes(out)
    assert len(episodes) == 3 and summary["episodes"] == 2
    np.testing.assert_array_equal(np.stack(episodes[0][1]), np.stack(base[0][1]))
    first, end = base_attrs["seeds_tried"]
    assert attrs["seeds_tried"] == [first, end + 2]
    assert attrs["dagger"] == {"model": "hold/1", "beta": 0.5, "episodes": 2, "aggregated": demos}
    with pytest.raises(ValueError, match="holds candy_push demonstrations, not painting"):
        collect_dagger("painting", 1, out, policy, demos, progress=False)
    with pytest.raises(ValueError, match="beta must be in"):
        collect_dagger("candy_push", 1, out, policy, demos, beta=1.0, progress=False)


def test_rendered_images_change_when_the_arm_moves():
    env = sim_robot.make("candy_push", images=True)
    obs0, _ = env.reset(seed=0)
    assert obs0["scene_image"].shape == (96, 96, 3) and obs0["scene_image"].dtype == np.uint8
    assert obs0["scene_image"].std() > 5  # not a blank frame
    target = obs0["ee_pos"][:2] + np.array([0.0, -0.08])
    for _ in range(10):
        obs, *_ = env.step(target)
    for cam in ("scene_image", "wrist_image"):
        diff = np.abs(obs[cam].astype(int) - obs0[cam].astype(int)).mean()
        assert diff > 1.0, f"{cam} did not change when the arm moved ({diff:.2f})"
    env.reset(seed=0)
    np.testing.assert_array_equal(env.render("scene"), obs0["scene_image"])  # same state, same frame
    with pytest.raises(ValueError, match="no camera named 'top'"):
        env.render("top")
    env.close()


def test_paint_shows_up_in_the_rendered_canvas():
    env = sim_robot.make("painting")
    obs, _ = env.reset(seed=1)
    before = env.render("scene", (120, 160))
    expert = env.make_expert(1)
    for _ in range(60):
        obs, *_ = env.step(expert.act(obs))
    assert obs["tool"][1] > 0.2  # coverage grew
    after = env.render("scene", (120, 160))
    red = lambda im: ((im[..., 0] > 150) & (im[..., 1] < 80) & (im[..., 2] < 80)).sum()  # noqa: E731
    assert red(after) > red(before) + 20


@pytest.mark.slow  # expert episodes
def test_collect_cli_prints_the_expert_table(tmp_path):
    out = tmp_path / "cp.zarr"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_robot.collect",
            "--task",
            "peg_in_hole",
            "--episodes",
            "2",
            "--out",
            str(out),
            "--seed",
            "3",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "success_rate" in r.stdout and "avg_jerk" in r.stdout and "expert" in r.stdout
    assert len(zarr.open(str(out), mode="r")["meta/episode_ends"]) == 2


def test_render_cli_writes_a_video(tmp_path):
    out = tmp_path / "ep.mp4"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_robot.render",
            "--task",
            "peg_in_hole",
            "--policy",
            "expert",
            "--out",
            str(out),
            "--width",
            "160",
            "--height",
            "120",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) > 10 and frames[0].shape == (120, 160, 3)
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 1.0
