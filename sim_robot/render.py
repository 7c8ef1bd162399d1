"""Write a watchable video of one episode.

    python -m sim_robot.render --task painting --policy expert --out episode.mp4 [--seed 0] [--camera scene]

Frames come from the offscreen renderer (320x240 by default) at the control rate and are written with
OpenCV's VideoWriter (mp4v), or as an animated GIF for a .gif name; the episode's metrics are printed.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from . import TASKS, make
from .metrics import format_table, summarize
from .rollout import Episode


def write_video(frames: list[np.ndarray], out: str, fps: float) -> None:
    """An MP4 (OpenCV's mp4v), or with a .gif name an animated GIF at half the frames' size and every second frame
    (Pillow), small enough for a README."""
    if not frames:
        raise ValueError("no frames to write")
    if out.endswith(".gif"):
        from PIL import Image

        images = [Image.fromarray(f).reduce(2) for f in frames[::2]]
        images[0].save(out, save_all=True, append_images=images[1:], duration=int(2000 / fps), loop=0, optimize=True)
        return
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(out, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV could not open {out!r} for writing (mp4v)")
    try:
        for f in frames:
            vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    finally:
        vw.release()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.render", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument(
        "--policy",
        default="expert",
        choices=["expert"],
        help="the scripted expert (policies served by the server: see sim_robot.run)",
    )
    p.add_argument("--out", required=True, help="output video (.mp4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default="scene", choices=["scene", "wrist"])
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    args = p.parse_args(argv)
    env = make(args.task)
    expert = env.make_expert(args.seed)
    ep = Episode(
        env,
        seed=args.seed,
        n_obs_steps=1,
        record_frames=True,
        frame_size=(args.height, args.width),
        frame_camera=args.camera,
    )
    while not ep.done:
        ep.tick(expert.act(ep.obs))
    write_video(ep.frames, args.out, env.control_hz)
    env.close()
    print(f"wrote {len(ep.frames)} frames ({ep.steps / env.control_hz:.1f} s) to {args.out}")
    print(format_table({args.policy: summarize([ep.metrics])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
