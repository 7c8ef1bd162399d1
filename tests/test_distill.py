"""Consistency distillation (training.distill): the student moves toward the teacher's DDIM-16 chunk, resumes
exactly, and its bundle declares and serves its own scheduler."""

from __future__ import annotations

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
from training.distill import teacher_gap
from training.export import load_policy


def val_windows(run) -> data_lib.SequenceDataset:
    config = json.loads((run / "config.json").read_text())
    data, ends = data_lib.read_demonstrations(config["data"]["path"])
    cfg = config["policy"]
    _, val = data_lib.split_episodes(len(ends), config["train"]["val_ratio"], config["train"]["seed"])
    return data_lib.SequenceDataset(
        data, ends, val, list(cfg["obs_spec"]), cfg["horizon"], cfg["n_obs_steps"], cfg["n_action_steps"]
    )


@pytest.mark.parametrize("method", ["consistency", "kd"])
def test_the_distilled_one_step_chunk_is_closer_to_the_teachers_ddim16_than_the_undistilled_students(
    tiny_teacher, tiny_student, tmp_path, method
):
    """Fails if distillation is skipped: the student with 0 epochs is the teacher's weights, and its gap is the
    baseline the distilled one must beat."""
    run_cli("training.distill", str(tiny_teacher), "--out", str(tmp_path / "none"), "--epochs", "0", *TINY_DISTILL_ARGS)
    teacher = load_policy(tiny_teacher)[0]
    untrained = load_policy(tmp_path / "none")[0]
    if method == "consistency":
        distilled = load_policy(tiny_student)[0]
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
    before = teacher_gap(untrained, teacher, windows, 32, 2, 1, 16)
    after = teacher_gap(distilled, teacher, windows, 32, 2, 1, 16)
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
