"""Run inside a venv that has LeRobot's dataset package: load a LeRobotDataset with LeRobot's own loader and save
every frame's action, low-dim observations and camera frames (uint8) to an npz for the tests to compare.

    python devkit/lerobot_loader.py DATASET_DIR OUT.npz

It imports nothing of ours: the venv holds `lerobot-dataset` (or `lerobot`) and its dependencies only.
"""

import sys

import numpy as np

try:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
except ImportError:
    from ledataset.datasets.lerobot_dataset import LeRobotDataset


def main(root: str, out: str) -> None:
    ds = LeRobotDataset("local/dpag", root=root, video_backend="torchcodec")
    columns: dict[str, list] = {}
    for i in range(ds.num_frames):
        for key, value in ds[i].items():
            if key == "task":
                continue
            arr = value.numpy()
            if key.startswith("observation.images."):
                arr = np.rint(arr.transpose(1, 2, 0) * 255).astype(np.uint8)  # LeRobot gives float (C, H, W) in [0, 1]
            columns.setdefault(key, []).append(arr)
    np.savez(out, fps=ds.fps, num_episodes=ds.num_episodes, **{k: np.stack(v) for k, v in columns.items()})


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
