"""Shared fixtures: a tiny synthetic replay buffer, a tiny trained DP-AG run and its exported bundle."""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import tempfile
from pathlib import Path

import pytest

from devkit.datasets import write_reaching_zarr
from sim_robot.ledger import LEDGER_ENV

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("MUJOCO_GL", "egl")
# 2 cores shared by pytest, servers and trainers: one intra-op thread each avoids spin-wait oversubscription
os.environ.setdefault("OMP_NUM_THREADS", "1")
# the suite's scorings go to a ledger of its own, never results/ledger.csv (servers and CLIs inherit this)
os.environ[LEDGER_ENV] = os.path.join(tempfile.mkdtemp(prefix="dpag-test-ledger-"), "ledger.csv")


def run_cli(module: str, *args: str) -> None:
    """``python -m module args`` in this process: the CLI's own ``main(argv)``, without a new interpreter's
    seconds of importing torch (``python -m`` itself is exercised by the DDP, evaluate and collect CLI tests)."""
    main = importlib.import_module(module).main
    with contextlib.redirect_stdout(io.StringIO()) as out:
        rc = main(list(args))
    assert rc in (0, None), f"{module} {args} returned {rc}:\n{out.getvalue()[-3000:]}"


TINY_TRAIN_ARGS = (
    "--down-dims",
    "16",
    "32",
    "64",
    "--lowdim-hidden",
    "64",
    "--batch-size",
    "32",
    "--warmup-steps",
    "10",
    "--lr",
    "1e-3",
    "--val-every",
    "5",
    "--val-batches",
    "1",
)


@pytest.fixture(scope="session")
def reaching_zarr(tmp_path_factory) -> Path:
    return write_reaching_zarr(tmp_path_factory.mktemp("data") / "reaching.zarr")


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, reaching_zarr) -> Path:
    """A DP-AG run trained for a few seconds on the reaching data."""
    out = tmp_path_factory.mktemp("runs") / "tiny"
    run_cli(
        "training.train",
        "--data",
        str(reaching_zarr),
        "--out",
        str(out),
        "--algo",
        "dpag",
        "--epochs",
        "5",
        "--num-inference-steps",
        "10",
        "--task",
        "reaching",
        *TINY_TRAIN_ARGS,
    )
    return out


def exported(tmp_path_factory, run: Path, name: str) -> Path:
    """run exported by training.export into <models_dir>/<name>/1 (models_dir = the bundle's grandparent)."""
    out = tmp_path_factory.mktemp("models") / name / "1"
    run_cli("training.export", str(run), "--out", str(out))
    return out


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory, tiny_run) -> Path:
    """tiny_run exported into <models_dir>/tiny/1."""
    return exported(tmp_path_factory, tiny_run, "tiny")


#: training.distill's flags for the tiny teacher: enough steps on the reaching data to move the student
TINY_DISTILL_ARGS = ("--batch-size", "16", "--lr", "1e-3", "--warmup-steps", "10", "--val-batches", "1")


@pytest.fixture(scope="session")
def tiny_teacher(tmp_path_factory, reaching_zarr) -> Path:
    """A DP run trained on the reaching data long enough for its DDIM-16 chunks to differ from its 1-step ones
    (tiny_run's 5 epochs do not: there is nothing to distil)."""
    out = tmp_path_factory.mktemp("runs") / "tiny_teacher"
    run_cli(
        "training.train",
        "--data",
        str(reaching_zarr),
        "--out",
        str(out),
        "--algo",
        "dp",
        "--epochs",
        "30",
        *TINY_TRAIN_ARGS,
    )
    return out


def distilled(tmp_path_factory, teacher: Path, name: str, *method_args: str) -> Path:
    """teacher distilled by training.distill for 8 epochs into runs/<name>."""
    out = tmp_path_factory.mktemp("runs") / name
    run_cli(
        "training.distill",
        str(teacher),
        "--out",
        str(out),
        "--epochs",
        "8",
        "--val-every",
        "8",
        *method_args,
        *TINY_DISTILL_ARGS,
    )
    return out


@pytest.fixture(scope="session")
def tiny_student(tmp_path_factory, tiny_teacher) -> Path:
    """tiny_teacher distilled by training.distill into a consistency student (1 step by default)."""
    return distilled(tmp_path_factory, tiny_teacher, "tiny_student")


@pytest.fixture(scope="session")
def progressive_student(tmp_path_factory, tiny_teacher) -> Path:
    """tiny_teacher progressively distilled in one stage from DDIM-16 to 4 steps (--speedup 4)."""
    return distilled(tmp_path_factory, tiny_teacher, "progressive_student", "--method", "progressive", "--speedup", "4")


@pytest.fixture(scope="session")
def progressive_bundle(tmp_path_factory, progressive_student) -> Path:
    """progressive_student exported by training.export into <models_dir>/progressive_student/1."""
    return exported(tmp_path_factory, progressive_student, "progressive_student")


@pytest.fixture(scope="session")
def student_bundle(tmp_path_factory, tiny_student) -> Path:
    """tiny_student exported by training.export into <models_dir>/tiny_student/1."""
    return exported(tmp_path_factory, tiny_student, "tiny_student")


@pytest.fixture(scope="session")
def tiny_torch_policy(tiny_run):
    """The PyTorch EMA policy that tiny_bundle was exported from (eval mode)."""
    from training.export import load_policy

    return load_policy(tiny_run)[0]


@pytest.fixture(scope="session")
def ur5_bundle(tmp_path_factory) -> Path:
    """A tiny DP-AG trained in this session on scripted-expert UR5 candy_push demos, exported to
    <models>/candy_tiny/1."""
    root = tmp_path_factory.mktemp("ur5")
    data = root / "candy_push.zarr"
    run_cli("sim_robot.collect", "--task", "candy_push", "--episodes", "2", "--out", str(data), "--seed", "0")
    run_cli(
        "training.train",
        "--data",
        str(data),
        "--out",
        str(root / "run"),
        "--algo",
        "dpag",
        "--epochs",
        "2",
        "--num-inference-steps",
        "10",
        "--task",
        "candy_push",
        *TINY_TRAIN_ARGS,
    )
    out = root / "models" / "candy_tiny" / "1"
    run_cli("training.export", str(root / "run"), "--out", str(out))
    return out


@pytest.fixture(scope="session")
def source_bundle(tmp_path_factory) -> Path:
    """The hand-built ONNX bundle of devkit/tiny_bundle.py: what the server tests serve (no training needed;
    the exported ``tiny_bundle`` is checked against torch in test_server_torch_parity.py)."""
    from devkit.tiny_bundle import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("src_models"))


@pytest.fixture()
def models_dir(source_bundle, tmp_path) -> Path:
    """A fresh models dir holding a copy of the source bundle (tests may add versions and reload)."""
    from devkit.server_harness import copy_bundle

    d = tmp_path / "models"
    copy_bundle(source_bundle, d)
    return d


# fixtures whose cost makes every test that uses them slow: a model trained in the session, or scripted-expert
# episodes (tests/test_chunk_rows.py's oracle episode, tests/test_sim_collect.py's recorded demos)
SLOW_FIXTURES = {
    "tiny_run",
    "tiny_bundle",
    "tiny_torch_policy",
    "tiny_teacher",
    "tiny_student",
    "student_bundle",
    "progressive_student",
    "progressive_bundle",
    "ur5_bundle",
    "expert_episode",
    "peg_zarr",
}


def pytest_collection_modifyitems(items):
    """A test that needs a model trained, or expert episodes run, in this session is slow."""
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
