"""Collect scripted-expert demonstrations into a Diffusion Policy zarr replay buffer.

    python -m sim_robot.collect --task candy_push --episodes 100 --out candy_push.zarr [--images] [--seed 0]

Layout (DESIGN.md section 1): data/<obs key> and data/action, every step of every kept episode
concatenated on axis 0 (low-dim float32 (T, D), images uint8 (T, H, W, 3)); meta/episode_ends int64,
the exclusive end index of each episode. Only successful episodes are kept; seeds seed, seed+1, ...
are tried until --episodes have succeeded (at most 2 * episodes + 20 tries). Step t stores the
observation the expert saw and the action it took from it. The root attrs record the task,
control rate, obs_spec, action_dim and `seeds_tried` [first, end) (evaluations use seeds outside it).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import zarr
from tqdm import tqdm

from . import TASKS, make
from .metrics import format_table, summarize
from .rollout import Episode


def expert_episode(env, seed: int) -> tuple[dict[str, list], list, dict]:
    """One expert episode, stepped tick by tick: (observations per key, actions, metrics)."""
    expert = env.make_expert(seed)
    ep = Episode(env, seed=seed, n_obs_steps=1)
    obs_log: dict[str, list] = {k: [] for k in ep.obs}
    actions = []
    while not ep.done:
        for k, v in ep.obs.items():
            obs_log[k].append(v)
        a = np.asarray(expert.act(ep.obs), dtype=np.float32)
        actions.append(a)
        ep.tick(a)
    return obs_log, actions, ep.metrics


def write_zarr(path: str, episodes: list[tuple[dict[str, list], list]], env, seeds_tried: tuple[int, int]) -> None:
    root = zarr.open_group(path, mode="w")
    data = root.require_group("data")
    meta = root.require_group("meta")
    spec = env.obs_spec
    ends = np.cumsum([len(acts) for _, acts in episodes]).astype(np.int64)
    for key, s in spec.items():
        arr = np.concatenate([np.stack(obs[key]) for obs, _ in episodes]).astype(s["dtype"])
        chunks = (min(len(arr), 256 if s["image"] else 4096),) + arr.shape[1:]
        data.array(key, arr, chunks=chunks, overwrite=True)
    act = np.concatenate([np.stack(acts) for _, acts in episodes]).astype(np.float32)
    data.array("action", act, chunks=(min(len(act), 4096), act.shape[1]), overwrite=True)
    meta.array("episode_ends", ends, dtype=np.int64, overwrite=True)
    root.attrs.update(
        {
            "task": env.name,
            "control_hz": env.control_hz,
            "obs_spec": json.loads(json.dumps(spec)),
            "action_dim": env.action_dim,
            "seeds_tried": list(seeds_tried),
        }
    )


def collect(
    task: str, episodes: int, out: str, images: bool = False, seed: int = 0, progress: bool = True, **env_kwargs
) -> dict:
    """Collect `episodes` successful expert episodes; returns the expert's summary over all tries."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = make(task, images=images, **env_kwargs)
    kept, all_metrics = [], []
    max_tries = 2 * episodes + 20
    bar = tqdm(total=episodes, desc=f"{task} demos", unit="ep", disable=not progress)
    s = seed
    while len(kept) < episodes and len(all_metrics) < max_tries:
        obs, acts, m = expert_episode(env, s)
        all_metrics.append(m)
        if m["success"]:
            kept.append((obs, acts))
            bar.update(1)
        bar.set_postfix(success=f"{np.mean([x['success'] for x in all_metrics]):.0%}")
        s += 1
    bar.close()
    env.close()
    if len(kept) < episodes:
        raise RuntimeError(
            f"{task}: only {len(kept)} of {len(all_metrics)} expert episodes succeeded (wanted {episodes})"
        )
    write_zarr(out, kept, env, (seed, s))
    return summarize(all_metrics)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.collect", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--out", required=True, help="output .zarr directory (overwritten)")
    p.add_argument("--images", action="store_true", help="also record 96x96 scene and wrist RGB")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    summary = collect(args.task, args.episodes, args.out, images=args.images, seed=args.seed)
    print(f"wrote {args.episodes} episodes to {args.out}")
    print(format_table({"expert": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
