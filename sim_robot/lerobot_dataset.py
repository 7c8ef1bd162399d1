"""Write demonstrations as a LeRobotDataset, the layout most open robot-learning data is shared in.

    python -m sim_robot.collect --task peg_in_hole --episodes 100 --images --format lerobot --out data/peg_lerobot

v3.0 (the default) packs every episode into one parquet file (`data/chunk-000/file-000.parquet`) and one mp4
per camera (`videos/<feature>/chunk-000/file-000.mp4`); `meta/episodes/chunk-000/file-000.parquet` holds each
episode's rows and video span, `meta/tasks.parquet` the task, `meta/stats.json` the statistics LeRobot
normalises with, and `meta/info.json` the features, fps and path templates. v2.1, for older tools, holds one
parquet and one mp4 per episode with jsonl metadata. `training.lerobot_dataset` reads both.

Feature names follow LeRobot's convention: a camera key K becomes `observation.images.K` (a video), any other
observation key K `observation.K`, and the action `action`; the reader maps them back. What the collection knew
beyond the format (task, control rate, seeds tried, DART std) goes to `meta/collection.json`, which LeRobot's
tools ignore. Videos are encoded as LeRobot encodes them by default: AV1 (SVT-AV1), yuv420p, GOP 2, CRF 30.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from client.lerobot_names import COLLECTION_FILE, DEFAULT_CHUNKS_SIZE, INDEX_FEATURES, feature_name

CODEBASE_VERSIONS = ("v3.0", "v2.1")
#: `--video-codec` name -> the PyAV encoder; AV1 is LeRobot's default, H.264 what every decoder reads
VIDEO_ENCODERS = {"av1": "libsvtav1", "h264": "libx264"}
#: LeRobot's default encoder settings (lerobot.datasets.video_utils): a keyframe every 2 frames, CRF 30
ENCODER_OPTIONS = {"g": "2", "crf": "30"}
PIX_FMT = "yuv420p"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V30_EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def _stats(x: np.ndarray, image: bool) -> dict[str, list]:
    """LeRobot's statistics of one feature: min, max, mean, std, count and quantiles q01..q99 over frames;
    per channel, scaled to [0, 1] and shaped (3, 1, 1), for a camera."""
    if image:
        flat = x.reshape(-1, x.shape[-1]).astype(np.float64) / 255.0
        shape: tuple[int, ...] = (x.shape[-1], 1, 1)
    else:
        flat = x.reshape(len(x), -1).astype(np.float64)
        shape = (flat.shape[1],)
    out = {
        "min": flat.min(0),
        "max": flat.max(0),
        "mean": flat.mean(0),
        "std": flat.std(0),
        **{f"q{round(q * 100):02d}": np.quantile(flat, q, axis=0) for q in QUANTILES},
    }
    stats = {k: v.reshape(shape).tolist() for k, v in out.items()}
    stats["count"] = [len(x)]
    return stats


def encode_video(path: Path, frames: np.ndarray, fps: int, codec: str) -> dict[str, Any]:
    """Encode uint8 (T, H, W, 3) frames as one mp4 stream; returns LeRobot's `info` entry for the feature."""
    path.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr below level 1
    height, width = frames.shape[1:3]
    with av.open(str(path), "w") as container:
        stream = container.add_stream(VIDEO_ENCODERS[codec], rate=fps, options=ENCODER_OPTIONS)
        stream.width, stream.height, stream.pix_fmt = width, height, PIX_FMT
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        container.mux(stream.encode())
    with av.open(str(path)) as container:
        codec_name = container.streams.video[0].codec_context.codec.canonical_name
    return {
        "video.height": int(height),
        "video.width": int(width),
        "video.codec": codec_name,
        "video.pix_fmt": PIX_FMT,
        "video.is_depth_map": False,
        "video.fps": int(fps),
        "video.channels": 3,
        "has_audio": False,
    }


def _column(x: np.ndarray) -> pa.Array:
    """A parquet column: scalars as they are, vectors as fixed-size lists (datasets' Sequence(length=D))."""
    if x.ndim == 1:
        return pa.array(x)
    flat = pa.array(x.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, x.shape[1])


def _tasks_table(task: str) -> pa.Table:
    """`meta/tasks.parquet` as pandas writes it: the task string is the frame's index, named `task`."""
    table = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([task])})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def write_lerobot(
    path: str | Path,
    data: dict[str, np.ndarray],
    episode_ends: np.ndarray,
    obs_spec: dict,
    fps: int,
    task: str,
    collection: dict | None = None,
    version: str = "v3.0",
    video_codec: str = "av1",
    robot_type: str = "ur5",
) -> Path:
    """Write ``data`` ({key: (N, ...)} with every step of every episode on axis 0, ``action`` among them) and
    its ``episode_ends`` (exclusive, as in the zarr layout) as a LeRobotDataset at ``path`` (replaced).
    ``obs_spec`` says which keys are cameras; ``collection`` goes to `meta/collection.json`."""
    if version not in CODEBASE_VERSIONS:
        raise ValueError(f"version must be one of {CODEBASE_VERSIONS}, got {version!r}")
    if video_codec not in VIDEO_ENCODERS:
        raise ValueError(f"video_codec must be one of {sorted(VIDEO_ENCODERS)}, got {video_codec!r}")
    if fps != int(fps) or fps <= 0:
        raise ValueError(f"LeRobot datasets need a positive integer fps, got {fps}")
    fps = int(fps)
    root = Path(path)
    if root.exists():
        shutil.rmtree(root)
    (root / "meta").mkdir(parents=True)
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.r_[0, ends[:-1]]
    n = int(ends[-1])
    episode_index = np.repeat(np.arange(len(ends)), ends - starts)
    frame_index = np.arange(n) - starts[episode_index]
    index_columns = {
        "timestamp": (frame_index / fps).astype(np.float32),
        "frame_index": frame_index.astype(np.int64),
        "episode_index": episode_index.astype(np.int64),
        "index": np.arange(n, dtype=np.int64),
        "task_index": np.zeros(n, dtype=np.int64),
    }
    keys = [*obs_spec, "action"]
    cameras = [k for k in obs_spec if obs_spec[k]["image"]]
    names = {k: feature_name(k, k in cameras) for k in keys}
    features: dict[str, dict] = {}
    for k in keys:
        x = data[k]
        if k in cameras:
            features[names[k]] = {
                "dtype": "video",
                "shape": list(x.shape[1:]),
                "names": ["height", "width", "channels"],
            }
        else:
            dim = int(np.prod(x.shape[1:]))
            features[names[k]] = {"dtype": "float32", "shape": [dim], "names": [f"{k}.{i}" for i in range(dim)]}
    features.update(INDEX_FEATURES)
    lowdim = {names[k]: data[k].reshape(n, -1).astype(np.float32) for k in keys if k not in cameras}
    stats = {names[k]: _stats(data[k], k in cameras) for k in keys}
    for name, col in index_columns.items():
        stats[name] = _stats(col[:, None], False)

    def episode_stats(e: int) -> dict[str, dict]:
        s, t = int(starts[e]), int(ends[e])
        out = {names[k]: _stats(data[k][s:t], k in cameras) for k in keys}
        out.update({name: _stats(col[s:t, None], False) for name, col in index_columns.items()})
        return out

    def table(rows: slice) -> pa.Table:
        cols = {name: _column(x[rows]) for name, x in lowdim.items()}
        cols.update({name: _column(x[rows]) for name, x in index_columns.items()})
        return pa.table(cols)

    info: dict[str, Any] = {
        "codebase_version": version,
        "robot_type": robot_type,
        "total_episodes": len(ends),
        "total_frames": n,
        "total_tasks": 1,
        "chunks_size": DEFAULT_CHUNKS_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{len(ends)}"},
        "features": features,
    }
    if version == "v3.0":
        info.update(
            {
                "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200,
                "data_path": V30_DATA_PATH,
                "video_path": V30_VIDEO_PATH if cameras else None,
            }
        )
        data_file = root / V30_DATA_PATH.format(chunk_index=0, file_index=0)
        data_file.parent.mkdir(parents=True)
        pq.write_table(table(slice(0, n)), data_file)
        for k in cameras:
            video = root / V30_VIDEO_PATH.format(video_key=names[k], chunk_index=0, file_index=0)
            features[names[k]]["info"] = encode_video(video, data[k], fps, video_codec)
        episodes: dict[str, list] = {
            "episode_index": list(range(len(ends))),
            "tasks": [[task]] * len(ends),
            "length": (ends - starts).tolist(),
            "data/chunk_index": [0] * len(ends),
            "data/file_index": [0] * len(ends),
            "dataset_from_index": starts.tolist(),
            "dataset_to_index": ends.tolist(),
        }
        for k in cameras:
            episodes[f"videos/{names[k]}/chunk_index"] = [0] * len(ends)
            episodes[f"videos/{names[k]}/file_index"] = [0] * len(ends)
            episodes[f"videos/{names[k]}/from_timestamp"] = (starts / fps).tolist()
            episodes[f"videos/{names[k]}/to_timestamp"] = (ends / fps).tolist()
        episodes["meta/episodes/chunk_index"] = [0] * len(ends)
        episodes["meta/episodes/file_index"] = [0] * len(ends)
        per_episode = [episode_stats(e) for e in range(len(ends))]
        for feat in per_episode[0]:
            for stat in per_episode[0][feat]:
                episodes[f"stats/{feat}/{stat}"] = [ep[feat][stat] for ep in per_episode]
        (root / V30_EPISODES_PATH).parent.mkdir(parents=True)
        pq.write_table(pa.table(episodes), root / V30_EPISODES_PATH)
        pq.write_table(_tasks_table(task), root / "meta/tasks.parquet")
    else:
        info.update(
            {
                "total_chunks": (len(ends) - 1) // DEFAULT_CHUNKS_SIZE + 1,
                "total_videos": len(cameras) * len(ends),
                "data_path": V21_DATA_PATH,
                "video_path": V21_VIDEO_PATH if cameras else None,
            }
        )
        with open(root / "meta/episodes.jsonl", "w") as eps, open(root / "meta/episodes_stats.jsonl", "w") as est:
            for e in range(len(ends)):
                s, t, chunk = int(starts[e]), int(ends[e]), e // DEFAULT_CHUNKS_SIZE
                data_file = root / V21_DATA_PATH.format(episode_chunk=chunk, episode_index=e)
                data_file.parent.mkdir(parents=True, exist_ok=True)
                pq.write_table(table(slice(s, t)), data_file)
                for k in cameras:
                    video = root / V21_VIDEO_PATH.format(episode_chunk=chunk, video_key=names[k], episode_index=e)
                    features[names[k]]["info"] = encode_video(video, data[k][s:t], fps, video_codec)
                eps.write(json.dumps({"episode_index": e, "tasks": [task], "length": t - s}) + "\n")
                est.write(json.dumps({"episode_index": e, "stats": episode_stats(e)}) + "\n")
        (root / "meta/tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": task}) + "\n")
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    (root / "meta/stats.json").write_text(json.dumps(stats, indent=2))
    (root / COLLECTION_FILE).write_text(json.dumps(collection or {}, indent=2))
    return root
