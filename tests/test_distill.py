"""Distillation (training.distill: consistency, knowledge and progressive): the student moves toward the teacher's
DDIM-16 chunk, resumes exactly, and its bundle declares and serves its own scheduler."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from conftest import TINY_DISTILL_ARGS, run_cli

from server.bundle import read_bundle
from server.runtime import OrtPolicy
from server.sampler import timesteps
from training import data as data_lib
from training.distill import DistillConfig, student_config, teacher_gap
from training.export import load_policy


def val_windows(run) -> data_lib.SequenceDataset:
    config = json.loads((run / "config.json").read_text())
    data, ends = data_lib.read_demonstrations(config["data"]["path"])
    cfg = config["policy"]
    _, val = data_lib.split_episodes(len(ends), config["train"]["val_ratio"], config["train"]["seed"])
    return data_lib.SequenceDataset(
        data, ends, val, list(cfg["obs_spec"]), cfg["horizon"], cfg["n_obs_steps"], cfg["n_action_steps"]
    )


@pytest.mark.parametrize("method", ["consistency", "kd", "progressive"])
def test_the_distilled_chunk_is_closer_to_the_teachers_ddim16_than_the_undistilled_students(
    request, tiny_teacher, tmp_path, method
):
    """At the student's default steps (1; the progressive student's 4). Fails if distillation is skipped: the
    student with 0 epochs is the teacher's weights, and its gap is the baseline the distilled one must beat."""
    speedup = ("--speedup", "4") if method == "progressive" else ()
    untrained_run = tmp_path / "none"
    run_cli(
        "training.distill", str(tiny_teacher), "--out", str(untrained_run), "--epochs", "0", "--method", method,
        *speedup, *TINY_DISTILL_ARGS,
    )  # fmt: skip
    teacher = load_policy(tiny_teacher)[0]
    untrained = load_policy(untrained_run)[0]
    if method == "consistency":
        distilled = load_policy(request.getfixturevalue("tiny_student"))[0]
    elif method == "progressive":
        distilled = load_policy(request.getfixturevalue("progressive_student"))[0]
    else:
        kd = tmp_path / "kd"
        run_cli(
            "training.distill",
            str(tiny_teacher),
            "--out",
            str(kd),
            "--method",
            "kd",
            "--epochs",
            "8",
            "--val-every",
            "8",
            *TINY_DISTILL_ARGS,
        )
        distilled = load_policy(kd)[0]
    for name, t in teacher.state_dict().items():
        assert torch.equal(untrained.state_dict()[name], t), name  # skipping distillation changes nothing
    windows = val_windows(tiny_teacher)
    steps = distilled.cfg.num_inference_steps
    assert steps == untrained.cfg.num_inference_steps == (4 if method == "progressive" else 1)
    before = teacher_gap(untrained, teacher, windows, 32, 2, steps, 16)
    after = teacher_gap(distilled, teacher, windows, 32, 2, steps, 16)
    assert after < 0.9 * before, (before, after)


def test_distillation_resumes_exactly(tiny_teacher, tmp_path):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    args = ("--epochs", "2", "--val-every", "2", "--checkpoint-every", "1", *TINY_DISTILL_ARGS)
    run_cli("training.distill", str(tiny_teacher), "--out", str(straight), *args)
    (resumed / "checkpoints").mkdir(parents=True)  # the run as it stood after epoch 1, then resumed
    shutil.copy(straight / "checkpoints/epoch_0001.pt", resumed / "checkpoints/latest.pt")
    shutil.copy(straight / "config.json", resumed / "config.json")
    rows = (straight / "metrics.csv").read_text().splitlines()
    (resumed / "metrics.csv").write_text("\n".join(rows[:2]) + "\n")
    run_cli("training.distill", str(tiny_teacher), "--out", str(resumed), "--resume")
    a = torch.load(straight / "checkpoints/latest.pt", weights_only=True)["ema"]["model"]
    b = torch.load(resumed / "checkpoints/latest.pt", weights_only=True)["ema"]["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (resumed / "loss_curve.png").stat().st_size > 0
    again = (resumed / "metrics.csv").read_text().splitlines()
    assert again[0].split(",")[:4] == ["epoch", "step", "lr", "loss"] and len(again) == 3
    assert again[2].split(",")[:4] == rows[2].split(",")[:4]


def test_the_student_bundle_declares_its_scheduler_and_samples_in_one_call(student_bundle):
    b = read_bundle(student_bundle)
    sch = b.meta["scheduler"]
    assert sch["type"] == "consistency"
    assert sch["timesteps"] == sorted(timesteps(16, 100)) == list(range(0, 91, 6))
    assert (b.default_steps, b.max_steps) == (1, 16)
    pol = OrtPolicy(b, intra_op_threads=1)
    assert pol.noise([0], 1).shape[1] == 1 and pol.noise([0], 4).shape[1] == 4
    calls = []
    run_eps = pol._run_eps
    pol._run_eps = lambda *a: calls.append(1) or run_eps(*a)  # type: ignore[method-assign]
    obs = {k: np.zeros((1, b.n_obs_steps, *s["shape"]), np.float32) for k, s in b.obs_spec.items()}
    chunk = pol.predict(obs, pol.noise([3], 1), 1)
    assert len(calls) == 1 and np.isfinite(chunk).all()
    with pytest.raises(ValueError, match=r"num_steps must be in \[1, 16\]"):
        pol.noise([0], 17)


def test_the_progressive_bundle_samples_ddim_at_its_own_timesteps(progressive_bundle):
    b = read_bundle(progressive_bundle)
    sch = b.meta["scheduler"]
    assert sch["type"] == "progressive" and sch["timesteps"] == [18, 42, 66, 90]  # every 4th of DDIM-16's, top down
    assert (b.default_steps, b.max_steps) == (4, 4)
    pol = OrtPolicy(b, intra_op_threads=1)
    assert pol.noise([0], 4).shape[1] == 1  # deterministic: x_T alone
    seen = []
    run_eps = pol._run_eps
    pol._run_eps = lambda x, t, c: seen.append(int(t[0])) or run_eps(x, t, c)  # type: ignore[method-assign]
    obs = {k: np.zeros((1, b.n_obs_steps, *s["shape"]), np.float32) for k, s in b.obs_spec.items()}
    chunk = pol.predict(obs, pol.noise([3], 4), 4)
    assert seen == [90, 66, 42, 18] and np.isfinite(chunk).all() and np.abs(chunk).max() > 0
    with pytest.raises(ValueError, match=r"num_steps must be in \[1, 4\]"):
        pol.noise([0], 5)


def test_a_second_progressive_stage_halves_the_first_students_steps(progressive_student, tmp_path):
    run_cli(
        "training.distill", str(progressive_student), "--out", str(tmp_path / "s2"), "--method", "progressive",
        "--epochs", "1", *TINY_DISTILL_ARGS,
    )  # fmt: skip
    second = load_policy(tmp_path / "s2")[0]
    assert second.cfg.progressive_timesteps == (42, 90) and second.cfg.num_inference_steps == 2
    consistency_student = dataclasses.replace(
        second.cfg, progressive_timesteps=(), consistency_timesteps=tuple(range(0, 91, 6))
    )
    with pytest.raises(SystemExit, match="already a consistency student"):
        student_config(consistency_student, DistillConfig(method="progressive"))
    with pytest.raises(SystemExit, match="--speedup 4 must divide the teacher's 2 steps"):
        student_config(second.cfg, DistillConfig(method="progressive", speedup=4))
