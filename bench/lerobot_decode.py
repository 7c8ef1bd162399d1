"""What reading a LeRobotDataset costs: video decode per frame, and a whole read against the zarr copy.

    python -m bench.lerobot_decode --zarr data/peg_in_hole_rgb64.zarr --lerobot data/peg_in_hole_rgb64_lerobot \
        [--frames 2000] [--repeats 3] [--csv results/lerobot/decode.csv]

Part 1 encodes the zarr's first ``--frames`` camera frames with each codec `sim_robot.collect --format lerobot`
offers (AV1 and H.264, LeRobot's settings) and times `training.lerobot_dataset.decode_video` over the file,
against reading the same frames from the zarr: ms per frame and the codec's mean error in grey levels. Part 2
times `training.data.read_demonstrations` on both copies of the same demonstrations (every key), and counts
the video files decoded, which is what a training run pays once before its first epoch. Best of ``--repeats``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np
import zarr

from sim_robot.lerobot_dataset import VIDEO_ENCODERS, encode_video
from training import data as data_lib
from training import lerobot_dataset
from training.outputs import write_csv_rows


def best_of(repeats: int, fn) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.lerobot_decode", description=__doc__.split("\n\n")[0])
    p.add_argument("--zarr", required=True)
    p.add_argument("--lerobot", required=True, help="the same demonstrations as a LeRobotDataset")
    p.add_argument("--key", default="scene_image")
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--csv", default=None)
    args = p.parse_args(argv)
    source = zarr.open_group(args.zarr, mode="r")["data"][args.key]
    n = min(args.frames, len(source))
    frames = source[:n]
    rows = []
    t_zarr, _ = best_of(args.repeats, lambda: source[:n])
    rows.append({"what": f"zarr read, {args.key}", "frames": n, "ms_per_frame": 1e3 * t_zarr / n, "mae": 0.0})
    spec = {"shape": list(frames.shape[1:])}
    with tempfile.TemporaryDirectory() as tmp:
        for codec in VIDEO_ENCODERS:
            file = Path(tmp) / f"{codec}.mp4"
            info = encode_video(file, frames, 10, codec)
            t, decoded = best_of(
                args.repeats, lambda f=file, i=info: lerobot_dataset.decode_video(f, args.key, {**spec, "info": i})
            )
            mae = float(np.abs(decoded.astype(int) - frames.astype(int)).mean())
            rows.append(
                {
                    "what": f"decode {codec} ({info['video.codec']})",
                    "frames": n,
                    "ms_per_frame": 1e3 * t / n,
                    "mae": mae,
                }
            )
    decodes = []
    real_decode = lerobot_dataset.decode_video

    def counting(*a, **kw):
        decodes.append(a[0])
        return real_decode(*a, **kw)

    total = int(data_lib.read_demonstrations(args.zarr)[1][-1])
    t_z, _ = best_of(args.repeats, lambda: data_lib.read_demonstrations(args.zarr))
    with mock.patch.object(lerobot_dataset, "decode_video", counting):
        t_l, _ = best_of(args.repeats, lambda: data_lib.read_demonstrations(args.lerobot))
    files = len(decodes) // args.repeats
    rows.append({"what": "read_demonstrations, zarr", "frames": total, "ms_per_frame": 1e3 * t_z / total, "mae": None})
    rows.append(
        {
            "what": f"read_demonstrations, LeRobot ({files} video files decoded once each)",
            "frames": total,
            "ms_per_frame": 1e3 * t_l / total,
            "mae": None,
        }
    )
    print(f"{'what':<62} {'frames':>7} {'ms/frame':>9} {'MAE':>6}")
    for r in rows:
        mae = f"{r['mae']:.2f}" if r["mae"] is not None else ""
        print(f"{r['what']:<62} {r['frames']:>7} {r['ms_per_frame']:>9.4f} {mae:>6}")
    print(f"whole read: zarr {t_z:.2f} s, LeRobot {t_l:.2f} s ({t_l / t_z:.1f}x), for {total} steps")
    if args.csv:
        write_csv_rows(rows, args.csv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
