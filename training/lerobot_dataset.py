"""Read a local LeRobotDataset (v3.0, or v2.0/v2.1) as the replay-buffer arrays training uses.

`read_lerobot` returns what `training.data.read_replay_buffer` returns for a zarr, {key: every step of every
episode on axis 0} and the exclusive end of each episode, plus the dataset's fps. Feature names become keys by
LeRobot's convention, inverted: `observation.images.K` and `observation.K` are key K, `action` stays `action`,
and ``rename`` ({feature: key}) overrides any of them (`observation.state` -> `ee_pos`, say). Low-dim features
are read from the parquet files, and camera features (dtype video) decoded from their mp4s with PyAV, each
file once, so a training run decodes every frame exactly once. The `lerobot` package is not needed.

A dataset whose metadata disagrees with its files is refused with an error that names the file and the field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from client.lerobot_names import COLLECTION_FILE, DEFAULT_CHUNKS_SIZE, INDEX_FEATURES, feature_key

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
INFO_FILE = "meta/info.json"


def is_lerobot_dataset(path: str | Path) -> bool:
    return (Path(path) / INFO_FILE).is_file()


def read_info(path: str | Path) -> dict[str, Any]:
    """`meta/info.json`, checked for the fields this reader relies on."""
    file = Path(path) / INFO_FILE
    try:
        info = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{file}: cannot read it as JSON ({e})") from e
    for field in ("codebase_version", "fps", "features", "data_path", "total_episodes"):
        if field not in info:
            raise ValueError(f"{file}: has no {field!r}")
    if info["codebase_version"] not in SUPPORTED_VERSIONS:
        raise ValueError(f"{file}: codebase_version {info['codebase_version']!r} is not one of {SUPPORTED_VERSIONS}")
    return info


def collection_record(path: str | Path) -> dict:
    """What `sim_robot.collect` recorded beside the data (task, control rate, seeds tried, DART std), or for
    another tool's dataset its fps as the control rate."""
    file = Path(path) / COLLECTION_FILE
    record = json.loads(file.read_text()) if file.is_file() else {}
    record.setdefault("control_hz", float(read_info(path)["fps"]))
    return record


def _episodes(root: Path, info: dict) -> list[dict[str, Any]]:
    """Each episode's metadata row, ordered by episode index."""
    if info["codebase_version"] == "v3.0":
        files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise ValueError(f"{root / 'meta/episodes'}: no chunk-*/file-*.parquet (the episodes metadata)")
        rows = [r for f in files for r in pq.read_table(f).select(_episode_columns(f)).to_pylist()]
    else:
        file = root / "meta/episodes.jsonl"
        if not file.is_file():
            raise ValueError(f"{file}: missing (the episodes metadata of a {info['codebase_version']} dataset)")
        rows = [json.loads(line) for line in file.read_text().splitlines() if line.strip()]
    rows.sort(key=lambda r: r["episode_index"])
    if len(rows) != info["total_episodes"]:
        raise ValueError(
            f"{root / INFO_FILE}: total_episodes is {info['total_episodes']} "
            f"but the episodes metadata lists {len(rows)}"
        )
    return rows


def _episode_columns(file: Path) -> list[str]:
    names = pq.read_schema(file).names
    for needed in ("episode_index", "length"):
        if needed not in names:
            raise ValueError(f"{file}: has no column {needed!r}")
    return [n for n in names if not n.startswith("stats/")]


def _data_files(root: Path, info: dict, episodes: list[dict]) -> list[Path]:
    if info["codebase_version"] == "v3.0":
        pairs = sorted({(int(e["data/chunk_index"]), int(e["data/file_index"])) for e in episodes})
        return [root / info["data_path"].format(chunk_index=c, file_index=f) for c, f in pairs]
    chunks = int(info.get("chunks_size", DEFAULT_CHUNKS_SIZE))
    return [
        root / info["data_path"].format(episode_chunk=e["episode_index"] // chunks, episode_index=e["episode_index"])
        for e in episodes
    ]


def _column_array(table: pa.Table, name: str, shape: list[int], file: Path) -> np.ndarray:
    column = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        flat = column.flatten().to_numpy(zero_copy_only=False)
        width = int(np.prod(shape))
        if len(flat) != len(column) * width:
            raise ValueError(
                f"{file}: column {name!r} holds rows of {len(flat) / max(len(column), 1):g} values, "
                f"but meta/info.json's shape is {shape}"
            )
        return flat.reshape(len(column), *shape)
    arr = column.to_numpy(zero_copy_only=False)
    if int(np.prod(shape)) != 1:
        raise ValueError(f"{file}: column {name!r} is a scalar, but meta/info.json's shape is {shape}")
    return arr.reshape(len(arr), *shape)


def _decodable(codec: str) -> bool:
    try:
        av.codec.Codec(codec, "r")
    except (av.error.FFmpegError, ValueError):  # UnknownCodecError is a ValueError in PyAV
        return False
    return True


def decode_video(file: Path, feature: str, spec: dict) -> np.ndarray:
    """Every frame of ``file`` as uint8 (T, H, W, 3), placed by its presentation time; the stream must be the
    codec and size that meta/info.json declares for ``feature``."""
    if not file.is_file():
        raise ValueError(f"{file}: missing (the video of feature {feature!r})")
    declared = (spec.get("info") or {}).get("video.codec")
    if declared is not None and not _decodable(declared):
        raise ValueError(
            f"{file}: meta/info.json's features.{feature}.info.video.codec is {declared!r}, a codec this PyAV "
            f"build ({av.__version__}) cannot decode"
        )
    channels_first = (spec.get("names") or [None])[0] == "channels"
    height, width = spec["shape"][1:3] if channels_first else spec["shape"][:2]
    with av.open(str(file)) as container:
        if not container.streams.video:
            raise ValueError(f"{file}: holds no video stream (feature {feature!r})")
        stream = container.streams.video[0]
        name = stream.codec_context.codec.canonical_name
        if declared is not None and name != declared:
            raise ValueError(
                f"{file}: the stream is {name!r}, but features.{feature}.info.video.codec says {declared!r}"
            )
        if (stream.height, stream.width) != (height, width):
            raise ValueError(
                f"{file}: frames are {stream.height}x{stream.width}, but features.{feature}.shape says {height}x{width}"
            )
        fps = float(stream.average_rate or stream.base_rate)
        frames: dict[int, np.ndarray] = {}
        for frame in container.decode(stream):
            frames[round(frame.time * fps)] = frame.to_ndarray(format="rgb24")
    n = max(frames) + 1 if frames else 0
    if len(frames) != n:
        raise ValueError(f"{file}: {n - len(frames)} of {n} frame times have no frame")
    return np.stack([frames[i] for i in range(n)]) if n else np.zeros((0, height, width, 3), np.uint8)


def _video_file(root: Path, info: dict, feature: str, episode: dict) -> tuple[Path, float]:
    """The mp4 that holds ``episode``'s frames of ``feature``, and the episode's first timestamp in it."""
    if info["codebase_version"] == "v3.0":
        try:
            chunk = int(episode[f"videos/{feature}/chunk_index"])
            index = int(episode[f"videos/{feature}/file_index"])
            start = float(episode[f"videos/{feature}/from_timestamp"])
        except KeyError as e:
            raise ValueError(
                f"{root / 'meta/episodes'}: episode {episode['episode_index']} has no {e.args[0]!r}"
            ) from e
        return root / info["video_path"].format(video_key=feature, chunk_index=chunk, file_index=index), start
    chunk = episode["episode_index"] // int(info.get("chunks_size", DEFAULT_CHUNKS_SIZE))
    file = info["video_path"].format(episode_chunk=chunk, video_key=feature, episode_index=episode["episode_index"])
    return root / file, 0.0


def read_lerobot(
    path: str | Path, keys: list[str] | None = None, rename: dict[str, str] | None = None
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """{key: (N, ...)} for ``keys`` and `action` (every float and video feature without ``keys``), and the
    exclusive end of each episode, from the LeRobotDataset at ``path``."""
    root = Path(path)
    info = read_info(root)
    features: dict[str, dict] = info["features"]
    if "action" not in [feature_key(f, rename) for f in features]:
        raise ValueError(f"{root / INFO_FILE}: no feature maps to key 'action' (features: {sorted(features)})")
    by_key: dict[str, str] = {}
    for feature, spec in features.items():
        if feature in INDEX_FEATURES:
            continue
        key = feature_key(feature, rename)
        if key in by_key:
            raise ValueError(
                f"{root / INFO_FILE}: features {by_key[key]!r} and {feature!r} both map to key {key!r}; rename one"
            )
        if keys is None and spec.get("dtype") not in ("video", "float32", "float64"):
            continue
        by_key[key] = feature
    wanted = sorted(by_key) if keys is None else sorted(set(keys) | {"action"})
    missing = [k for k in wanted if k not in by_key]
    if missing:
        raise ValueError(
            f"{root}: no feature maps to {missing}; the keys are { {k: f for k, f in sorted(by_key.items())} }"
        )
    for k in wanted:
        dtype = features[by_key[k]].get("dtype")
        if dtype == "image":
            raise ValueError(
                f"{root / INFO_FILE}: feature {by_key[k]!r} is stored as images inside the parquet "
                "(dtype 'image'); this reader takes cameras as video features"
            )
        if dtype not in ("video", "float32", "float64", "int64", "int32", "bool"):
            raise ValueError(f"{root / INFO_FILE}: feature {by_key[k]!r} has dtype {dtype!r}, not a number or a video")
    episodes = _episodes(root, info)
    lengths = np.array([int(e["length"]) for e in episodes], dtype=np.int64)
    ends = np.cumsum(lengths)
    lowdim = [k for k in wanted if features[by_key[k]]["dtype"] != "video"]
    cameras = [k for k in wanted if features[by_key[k]]["dtype"] == "video"]
    tables = []
    for file in _data_files(root, info, episodes):
        if not file.is_file():
            raise ValueError(f"{file}: missing (meta/info.json's data_path for an episode)")
        schema = pq.read_schema(file)
        for column in ["episode_index", "frame_index", "timestamp", *(by_key[k] for k in lowdim)]:
            if column not in schema.names:
                raise ValueError(f"{file}: has no column {column!r} that meta/info.json's features declare")
        tables.append(
            (
                file,
                pq.read_table(
                    file, columns=["episode_index", "frame_index", "timestamp", *(by_key[k] for k in lowdim)]
                ),
            )
        )
    order_parts, parts = [], {k: [] for k in lowdim}
    timestamps = []
    for file, table in tables:
        ep = table.column("episode_index").to_numpy()
        fr = table.column("frame_index").to_numpy()
        order_parts.append(np.stack([ep, fr], 1))
        timestamps.append(table.column("timestamp").to_numpy().astype(np.float64))
        for k in lowdim:
            parts[k].append(_column_array(table, by_key[k], features[by_key[k]]["shape"], file))
    index = np.concatenate(order_parts) if order_parts else np.zeros((0, 2), np.int64)
    order = np.lexsort((index[:, 1], index[:, 0]))
    index, ts = index[order], np.concatenate(timestamps)[order]
    first_file = tables[0][0] if tables else root
    for e, meta in enumerate(episodes):
        rows = int(np.sum(index[:, 0] == meta["episode_index"]))
        if rows != lengths[e]:
            raise ValueError(
                f"episode {meta['episode_index']}: the episodes metadata says length {lengths[e]}, "
                f"but {first_file.parent} holds {rows} rows"
            )
    data = {k: np.concatenate(parts[k])[order].astype(np.float32) for k in lowdim}
    starts = ends - lengths
    fps = float(info["fps"])
    cache: dict[Path, np.ndarray] = {}
    for k in cameras:
        feature = by_key[k]
        frames = []
        for e, meta in enumerate(episodes):
            file, start = _video_file(root, info, feature, meta)
            if file not in cache:
                cache[file] = decode_video(file, feature, features[feature])
            video = cache[file]
            at = np.rint((start + ts[starts[e] : ends[e]]) * fps).astype(np.int64)
            if len(at) and at[-1] >= len(video):
                raise ValueError(
                    f"{file}: holds {len(video)} frames, but episode {meta['episode_index']} needs frame "
                    f"{at[-1]} (from_timestamp {start:g} + timestamp {ts[ends[e] - 1]:g} at {fps:g} fps)"
                )
            frames.append(video[at])
        data[k] = np.concatenate(frames)
    return data, ends
