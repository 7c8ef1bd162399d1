"""Simulator speed: simulated seconds per wall second per task, with and without images, and ms per frame.

    python -m bench.sim_speed [--seconds 5]

Prints a table (no asserts). Each task runs its scripted expert for --seconds of simulated time
(physics 500 Hz, control 10 Hz); "images" renders both 96x96 cameras at every control tick.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import sim_robot


def sim_rate(task: str, images: bool, seconds: float) -> float:
    env = sim_robot.make(task, images=images, time_limit=seconds)
    seed = 0
    sim, wall = 0.0, 0.0
    while sim < seconds - 1e-9:
        expert = env.make_expert(seed)
        obs, _ = env.reset(seed=seed)
        t0 = time.perf_counter()
        while True:
            obs, _, term, trunc, info = env.step(expert.act(obs))
            if term or trunc or sim + info["time"] >= seconds:
                break
        wall += time.perf_counter() - t0
        sim += info["time"]
        seed += 1
    env.close()
    return sim / wall


def frame_ms(task: str, size: int, n: int = 50) -> float:
    env = sim_robot.make(task, image_size=size)
    env.reset(seed=0)
    env.render("scene", (size, size))
    t0 = time.perf_counter()
    for _ in range(n):
        env.render("scene", (size, size))
    ms = (time.perf_counter() - t0) / n * 1e3
    env.close()
    return ms


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per measurement")
    args = p.parse_args()
    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  cpus={os.cpu_count()}")
    print(f"{'task':20s} {'sim s/wall s (low-dim)':>24s} {'sim s/wall s (images)':>24s} {'ms/frame 96x96':>16s}")
    for task in sim_robot.TASKS:
        lo = sim_rate(task, False, args.seconds)
        hi = sim_rate(task, True, args.seconds)
        ms = frame_ms(task, 96)
        print(f"{task:20s} {lo:24.1f} {hi:24.1f} {ms:16.2f}")
    print(f"ms/frame 320x240 (video), candy_push: {frame_ms('candy_push', 240):.2f}")


if __name__ == "__main__":
    main()
