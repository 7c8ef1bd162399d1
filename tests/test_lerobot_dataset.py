"""LeRobotDataset in and out: `sim_robot.lerobot_dataset` writes v3.0 (and v2.1), `training.lerobot_dataset` reads
both back into the arrays a zarr gives; metadata that disagrees with the files is refused by name."""

from __future__ import annotations

import ctypes.util
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import REPO, TINY_TRAIN_ARGS, run_cli

from client.lerobot_names import INDEX_FEATURES, feature_key
from devkit import lerobot_venv
from sim_robot.lerobot_dataset import write_lerobot
from training import data as data_lib
from training.lerobot_dataset import decode_video, read_lerobot

SPEC = {
    "agent_pos": {"shape": [2], "dtype": "float32", "image": False},
    "ft": {"shape": [6], "dtype": "float32", "image": False},
    "scene": {"shape": [32, 32, 3], "dtype": "uint8", "image": True},
}
#: frames of smooth moving gradients: what a codec at CRF 30 keeps to within a few grey levels on average
FRAME_MAE_BOUND = 6.0


def synthetic(lengths: tuple[int, ...] = (12, 9, 15), seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    yy, xx = np.mgrid[0:32, 0:32]
    t = np.arange(n)[:, None, None]
    frames = np.stack(
        [128 + 100 * np.sin((xx + 2 * t) / 6), 128 + 100 * np.cos((yy - t) / 7), 64 + 2 * t + 0 * xx], -1
    ).clip(0, 255)
    data = {
        "agent_pos": rng.normal(size=(n, 2)).astype(np.float32),
        "ft": rng.normal(size=(n, 6)).astype(np.float32),
        "scene": frames.astype(np.uint8),
        "action": rng.normal(size=(n, 3)).astype(np.float32),
    }
    return data, np.cumsum(lengths).astype(np.int64)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    data, ends = synthetic()
    out = {}
    for version in ("v3.0", "v2.1"):
        root = tmp_path_factory.mktemp("lerobot") / version
        out[version] = write_lerobot(root, data, ends, SPEC, 10, "reach", {"task": "reaching"}, version=version)
    return data, ends, out


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_round_trip_keeps_every_low_dim_value_and_frames_within_the_codec(written, version):
    data, ends, roots = written
    back, back_ends = read_lerobot(roots[version])
    assert back_ends.tolist() == ends.tolist()
    assert sorted(back) == sorted(data)
    for k in ("agent_pos", "ft", "action"):
        assert back[k].dtype == np.float32
        assert np.array_equal(back[k], data[k]), k
    assert back["scene"].shape == data["scene"].shape and back["scene"].dtype == np.uint8
    err = np.abs(back["scene"].astype(int) - data["scene"].astype(int))
    assert err.mean() < FRAME_MAE_BOUND, err.mean()
    # every frame lands at its own step: a one-frame shift would cost far more than the codec does
    shifted = np.abs(back["scene"][1:].astype(int) - data["scene"][:-1].astype(int)).mean()
    assert shifted > 2 * err.mean()


def test_training_reads_a_lerobot_dataset_as_it_reads_the_zarr_layout(written):
    _, _, roots = written
    data, ends = data_lib.read_demonstrations(str(roots["v3.0"]), ["agent_pos", "scene"])
    assert sorted(data) == ["action", "agent_pos", "scene"]
    spec = data_lib.infer_obs_spec(data)
    assert spec["scene"]["image"] and not spec["agent_pos"]["image"]
    assert data_lib.collection_attrs(str(roots["v3.0"])) == {"task": "reaching", "control_hz": 10.0}


def test_rename_maps_features_to_the_bundles_keys(written):
    _, _, roots = written
    data, _ = read_lerobot(roots["v3.0"], ["pos", "scene"], rename={"observation.agent_pos": "pos"})
    assert "pos" in data and "agent_pos" not in data
    assert feature_key("observation.images.cam_high") == "cam_high"
    assert feature_key("observation.state") == "state"
    with pytest.raises(ValueError, match="no feature maps to \\['agent_pos'\\]"):
        read_lerobot(roots["v3.0"], ["agent_pos"], rename={"observation.agent_pos": "pos"})
    with pytest.raises(ValueError, match="renaming maps a LeRobotDataset"):
        data_lib.read_demonstrations("some.zarr", None, {"a": "b"})


def test_the_v30_layout_follows_lerobots_published_schema(written):
    """The parts of LeRobot v3.0 (lerobot.datasets.utils.DatasetInfo, DEFAULT_FEATURES, io_utils) its loader reads."""
    data, ends, roots = written
    root = roots["v3.0"]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    known = {
        "codebase_version",
        "fps",
        "features",
        "total_episodes",
        "total_frames",
        "total_tasks",
        "chunks_size",
        "data_files_size_in_mb",
        "video_files_size_in_mb",
        "data_path",
        "video_path",
        "robot_type",
        "splits",
    }
    assert set(info) == known  # LeRobot warns about, and drops, any other field
    assert (info["total_episodes"], info["total_frames"]) == (3, int(ends[-1]))
    assert info["splits"] == {"train": "0:3"}
    for name, spec in INDEX_FEATURES.items():
        assert info["features"][name] == spec
    video = info["features"]["observation.images.scene"]
    assert video["dtype"] == "video" and video["shape"] == [32, 32, 3]
    assert video["info"]["video.codec"] == "av1" and video["info"]["video.fps"] == 10
    assert info["features"]["observation.ft"] == {
        "dtype": "float32",
        "shape": [6],
        "names": [f"ft.{i}" for i in range(6)],
    }
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert table.schema.field("observation.ft").type == pa.list_(pa.float32(), 6)
    assert table.schema.field("timestamp").type == pa.float32()
    assert table.column("index").to_pylist() == list(range(int(ends[-1])))
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["dataset_to_index"] == ends.tolist()
    assert episodes["videos/observation.images.scene/from_timestamp"] == pytest.approx([0.0, 1.2, 2.1])
    assert episodes["tasks"] == [["reach"]] * 3
    assert len(episodes["stats/action/mean"]) == 3
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((root / "meta/stats.json").read_text())
    assert np.allclose(stats["action"]["mean"], data["action"].mean(0), atol=1e-6)
    assert np.array(stats["observation.images.scene"]["mean"]).shape == (3, 1, 1)
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def _copy(root, tmp_path):
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


def test_metadata_that_disagrees_with_its_files_is_refused_by_file_and_field(written, tmp_path):
    _, _, roots = written
    root = _copy(roots["v3.0"], tmp_path)
    data_file = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data_file)
    pq.write_table(table.drop(["observation.ft"]), data_file)
    with pytest.raises(ValueError, match=r"file-000.parquet: has no column 'observation.ft'"):
        read_lerobot(root)
    pq.write_table(table.drop(["timestamp"]), data_file)
    with pytest.raises(ValueError, match=r"file-000.parquet: has no column 'timestamp'"):
        read_lerobot(root)
    pq.write_table(table.slice(0, len(table) - 1), data_file)
    with pytest.raises(ValueError, match="episode 2: the episodes metadata says length 15, but .* holds 14 rows"):
        read_lerobot(root)
    pq.write_table(table, data_file)
    info_file = root / "meta/info.json"
    info = json.loads(info_file.read_text())
    info["features"]["observation.images.scene"]["info"]["video.codec"] = "h266_vvc"
    info_file.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="video.codec is 'h266_vvc', a codec this PyAV build .* cannot decode"):
        read_lerobot(root)
    info["features"]["observation.images.scene"]["info"]["video.codec"] = "h264"
    info_file.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="the stream is 'av1', but .*video.codec says 'h264'"):
        read_lerobot(root)
    info["features"]["observation.images.scene"]["info"]["video.codec"] = "av1"
    info["features"]["observation.images.scene"]["shape"] = [48, 48, 3]
    info_file.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="frames are 32x32, but features.observation.images.scene.shape says 48x48"):
        read_lerobot(root)
    info["total_episodes"] = 4
    info_file.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="total_episodes is 4 but the episodes metadata lists 3"):
        read_lerobot(root)
    del info["fps"]
    info_file.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="info.json: has no 'fps'"):
        read_lerobot(root)


def test_a_video_shorter_than_its_episodes_is_refused(written, tmp_path):
    data, ends, roots = written
    root = _copy(roots["v2.1"], tmp_path)
    short = {**data, "scene": data["scene"][:5]}
    spec = {"scene": SPEC["scene"]}
    other = write_lerobot(
        tmp_path / "short",
        {"scene": short["scene"], "action": data["action"][:5]},
        np.array([5]),
        spec,
        10,
        "reach",
        version="v2.1",
    )
    video = root / "videos/chunk-000/observation.images.scene/episode_000000.mp4"
    video.write_bytes((other / "videos/chunk-000/observation.images.scene/episode_000000.mp4").read_bytes())
    with pytest.raises(ValueError, match="episode_000000.mp4: holds 5 frames, but episode 0 needs frame 11"):
        read_lerobot(root)
    video.unlink()
    with pytest.raises(ValueError, match="episode_000000.mp4: missing"):
        read_lerobot(root)


def test_decode_places_each_frame_by_its_time(written):
    data, ends, roots = written
    frames = decode_video(
        roots["v3.0"] / "videos/observation.images.scene/chunk-000/file-000.mp4",
        "observation.images.scene",
        {"shape": [32, 32, 3], "info": {"video.codec": "av1"}},
    )
    assert frames.shape == (int(ends[-1]), 32, 32, 3)


def test_train_cli_trains_on_a_lerobot_dataset(written, tmp_path):
    _, _, roots = written
    run_cli(
        "training.train",
        "--data",
        str(roots["v2.1"]),
        "--out",
        str(tmp_path / "run"),
        "--algo",
        "dp",
        "--obs-keys",
        "agent_pos,ft",
        "--epochs",
        "1",
        "--horizon",
        "8",
        "--n-action-steps",
        "4",
        *TINY_TRAIN_ARGS,
    )
    config = json.loads((tmp_path / "run/config.json").read_text())
    assert config["data"]["episodes"] == 3
    assert sorted(config["policy"]["obs_spec"]) == ["agent_pos", "ft"]
    assert config["train"]["extra"]["task"] == "reaching"


@pytest.mark.slow
def test_collect_writes_the_same_demonstrations_as_lerobot_and_as_zarr(tmp_path):
    common = ["--task", "peg_in_hole", "--episodes", "2", "--images", "--image-size", "32", "--seed", "0"]
    run_cli("sim_robot.collect", *common, "--out", str(tmp_path / "d.zarr"))
    run_cli("sim_robot.collect", *common, "--out", str(tmp_path / "lr"), "--format", "lerobot")
    zarr_data, zarr_ends = data_lib.read_demonstrations(str(tmp_path / "d.zarr"))
    lr_data, lr_ends = data_lib.read_demonstrations(str(tmp_path / "lr"))
    assert lr_ends.tolist() == zarr_ends.tolist()
    assert sorted(lr_data) == sorted(zarr_data)
    for k, v in zarr_data.items():
        if v.dtype == np.uint8:
            assert np.abs(lr_data[k].astype(int) - v.astype(int)).mean() < FRAME_MAE_BOUND, k
        else:
            assert np.array_equal(lr_data[k], v), k
    assert data_lib.collection_attrs(str(tmp_path / "lr")) == data_lib.collection_attrs(str(tmp_path / "d.zarr"))


def lerobot_python() -> Path:
    """The interpreter of the venv that holds LeRobot's loader (``make test`` makes it first)."""
    failure = lerobot_venv.install_failure()
    if failure is not None:
        pytest.skip(
            f"LeRobot's loader does not install here ({failure}); the layout is checked against the published v3.0 "
            "schema in test_the_v30_layout_follows_lerobots_published_schema"
        )
    if ctypes.util.find_library("avcodec") is None:
        pytest.skip(
            "torchcodec, LeRobot's video backend, needs the system's FFmpeg libraries (Debian: libavcodec59 "
            "and its siblings, which .ci/run installs); the layout is checked against the published v3.0 "
            "schema in test_the_v30_layout_follows_lerobots_published_schema"
        )
    return lerobot_venv.PYTHON


@pytest.mark.slow
def test_lerobots_own_loader_reads_what_collect_writes(tmp_path):
    python = lerobot_python()
    run_cli(
        "sim_robot.collect",
        "--task",
        "peg_in_hole",
        "--episodes",
        "2",
        "--images",
        "--image-size",
        "32",
        "--out",
        str(tmp_path / "lr"),
        "--format",
        "lerobot",
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp_path / "hf")}
    subprocess.run(
        [str(python), "-P", str(REPO / "devkit/lerobot_loader.py"), str(tmp_path / "lr"), str(tmp_path / "theirs.npz")],
        check=True,
        env=env,
        timeout=600,
    )
    theirs = np.load(tmp_path / "theirs.npz")
    ours, ends = read_lerobot(tmp_path / "lr")
    assert int(theirs["num_episodes"]) == 2 and int(theirs["fps"]) == 10
    assert theirs["episode_index"].tolist() == np.repeat([0, 1], np.diff(np.r_[0, ends])).tolist()
    for k in ("action", "ee_pos", "ft", "hole_est"):
        assert np.array_equal(theirs["action" if k == "action" else f"observation.{k}"], ours[k]), k
    for k in ("scene_image", "wrist_image"):
        diff = np.abs(theirs[f"observation.images.{k}"].astype(int) - ours[k].astype(int))
        assert diff.max() <= 1, (k, diff.max())  # the same FFmpeg decode; rounding of LeRobot's float frames
