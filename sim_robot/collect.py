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
from typing import Any

import numpy as np
import zarr
from tqdm import tqdm

from . import TASKS, make
from .base import UR5Env
from .metrics import format_table, summarize
from .rollout import Episode

DART_RHO = 0.8  # tick-to-tick correlation of the injected perturbation: it drifts for about 5 ticks (0.5 s)


class DartPerturbation:
    """DART (Laskey et al., 2017): the robot executes the expert's action plus an AR(1) Gaussian perturbation of
    stationary std ``std`` (the action's units), while the demonstration records the expert's own action. The
    data then holds states off the expert's narrow path, each labelled with the expert's correction."""

    def __init__(self, std: float, dim: int, seed: int):
        self.std = std
        self.rng = np.random.default_rng([int(seed), 0xDA27])
        self.state = self.rng.normal(0.0, std, dim)

    def __call__(self, action: np.ndarray) -> np.ndarray:
        innov = self.rng.normal(0.0, self.std * np.sqrt(1 - DART_RHO**2), self.state.shape)
        self.state = DART_RHO * self.state + innov
        return (action + self.state).astype(np.float32)


def expert_episode(env: UR5Env, seed: int, dart_std: float = 0.0) -> tuple[dict[str, list], list, dict]:
    """One expert episode, stepped tick by tick: (observations per key, the expert's actions, metrics).
    ``dart_std`` > 0 executes each action with a DART perturbation (the recorded action stays the expert's)."""
    expert = env.make_expert(seed)
    perturb = DartPerturbation(dart_std, env.action_dim, seed) if dart_std > 0 else None
    ep = Episode(env, seed=seed, n_obs_steps=1)
    obs_log: dict[str, list] = {k: [] for k in ep.obs}
    actions = []
    while not ep.done:
        for k, v in ep.obs.items():
            obs_log[k].append(v)
        a = np.asarray(expert.act(ep.obs), dtype=np.float32)
        actions.append(a)
        ep.tick(a if perturb is None else perturb(a))
    return obs_log, actions, ep.metrics


def write_zarr(
    path: str,
    episodes: list[tuple[dict[str, list], list]],
    env: UR5Env,
    seeds_tried: tuple[int, int],
    dart_std: float = 0.0,
) -> None:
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
            "dart_std": dart_std,
        }
    )


def collect(
    task: str,
    episodes: int,
    out: str,
    images: bool = False,
    seed: int = 0,
    progress: bool = True,
    dart_std: float = 0.0,
    **env_kwargs: Any,
) -> dict:
    """Collect `episodes` successful expert episodes; returns the expert's summary over all tries."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not dart_std >= 0:
        raise ValueError(f"dart_std must be >= 0, got {dart_std}")
    env = make(task, images=images, **env_kwargs)
    kept, all_metrics = [], []
    max_tries = 2 * episodes + 20
    bar = tqdm(total=episodes, desc=f"{task} demos", unit="ep", disable=not progress)
    s = seed
    while len(kept) < episodes and len(all_metrics) < max_tries:
        obs, acts, m = expert_episode(env, s, dart_std)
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
    write_zarr(out, kept, env, (seed, s), dart_std)
    return summarize(all_metrics)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.collect", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--out", required=True, help="output .zarr directory (overwritten)")
    p.add_argument("--images", action="store_true", help="also record 96x96 scene and wrist RGB")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--dart-std",
        type=float,
        default=0.0,
        help="execute each expert action with a DART perturbation of this std (action units, e.g. m); "
        "the recorded action stays the expert's (default 0: none)",
    )
    args = p.parse_args(argv)
    summary = collect(args.task, args.episodes, args.out, images=args.images, seed=args.seed, dart_std=args.dart_std)
    print(f"wrote {args.episodes} episodes to {args.out}")
    print(format_table({"expert": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
