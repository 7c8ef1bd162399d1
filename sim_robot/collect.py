"""Collect scripted-expert demonstrations into a Diffusion Policy zarr replay buffer, or a LeRobotDataset.

    python -m sim_robot.collect --task candy_push --episodes 100 --out candy_push.zarr [--images] [--image-size 96]
    python -m sim_robot.collect --task candy_push --episodes 100 --out candy_push_lerobot --format lerobot

The LeRobotDataset layout (v3.0, or v2.1 with --lerobot-version) is `sim_robot.lerobot_dataset`'s.

Layout (DESIGN.md section 1): data/<obs key> and data/action, every step of every kept episode
concatenated on axis 0 (low-dim float32 (T, D), images uint8 (T, H, W, 3)); meta/episode_ends int64,
the exclusive end index of each episode. Only successful episodes are kept; seeds seed, seed+1, ...
are tried until --episodes have succeeded (at most 2 * episodes + 20 tries). Step t stores the
observation the expert saw and the action it took from it. The root attrs record the task,
control rate, obs_spec, action_dim and `seeds_tried` [first, end) (evaluations use seeds outside it).

DAgger (Ross et al., 2011), one round: with ``--dagger-server URL --aggregate-with demos.zarr`` a served policy
drives (the expert drives a chunk's worth of ticks with probability ``--dagger-beta``), every visited state is
labelled with the expert's action from it, and every episode is kept, failed ones included: they hold the
states the policy reaches. The output holds the aggregate, the demonstrations' episodes followed by the new
ones, with seeds continuing from the demonstrations' `seeds_tried`, so `seeds_tried` stays one range.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np
import zarr
from tqdm import tqdm

from client import PolicyClient
from client.protocol import ModelInfo, executed_rows

from . import TASKS, make
from .base import UR5Env
from .metrics import format_table, summarize
from .rollout import Episode

OUTPUT_FORMATS = ("zarr", "lerobot")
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


def dagger_episode(
    env: UR5Env, seed: int, policy: Any, info: ModelInfo, beta: float
) -> tuple[dict[str, list], list, dict]:
    """One DAgger episode: the policy drives each chunk's worth of ticks, or the expert with probability
    ``beta``; every tick records the observation and the expert's action from it (its state machine follows
    the visited states)."""
    expert = env.make_expert(seed)
    rng = np.random.default_rng([seed, 0xDA66E4])
    ep = Episode(env, seed=seed, n_obs_steps=info.n_obs_steps)
    obs_log: dict[str, list] = {k: [] for k in ep.obs}
    actions = []
    while not ep.done:
        if rng.random() < beta:
            rows: list = [None] * info.n_action_steps
        else:
            rows = list(
                executed_rows(
                    policy.predict(ep.obs_stack(), seed=int(rng.integers(2**31))), info.n_obs_steps, info.n_action_steps
                )
            )
        for row in rows:
            for k, v in ep.obs.items():
                obs_log[k].append(v)
            a = np.asarray(expert.act(ep.obs), dtype=np.float32)
            actions.append(a)
            if ep.tick(a if row is None else row):
                break
    return obs_log, actions, ep.metrics


def read_episodes(path: str) -> tuple[list[tuple[dict[str, list], list]], dict]:
    """The episodes of a zarr written by `write_zarr`, as `write_zarr` takes them, and its root attrs."""
    root = zarr.open_group(path, mode="r")
    ends = root["meta/episode_ends"][:]
    starts = np.r_[0, ends[:-1]]
    attrs = dict(root.attrs)
    data = {k: root["data"][k][:] for k in [*attrs["obs_spec"], "action"]}
    episodes = [
        ({k: list(data[k][s:e]) for k in attrs["obs_spec"]}, list(data["action"][s:e])) for s, e in zip(starts, ends)
    ]
    return episodes, attrs


def episode_arrays(
    episodes: list[tuple[dict[str, list], list]], spec: dict
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Episodes as the replay-buffer layout: {key: every step of every episode on axis 0} (``action`` among
    them, each key in its spec's dtype) and the exclusive end of each episode."""
    data = {k: np.concatenate([np.stack(obs[k]) for obs, _ in episodes]).astype(s["dtype"]) for k, s in spec.items()}
    data["action"] = np.concatenate([np.stack(acts) for _, acts in episodes]).astype(np.float32)
    return data, np.cumsum([len(acts) for _, acts in episodes]).astype(np.int64)


def collection_record(env: UR5Env, seeds_tried: tuple[int, int], dart_std: float) -> dict:
    """What a collection knew about its demonstrations, beside the data (the zarr's root attrs)."""
    return {
        "task": env.name,
        "control_hz": env.control_hz,
        "obs_spec": json.loads(json.dumps(env.obs_spec)),
        "action_dim": env.action_dim,
        "seeds_tried": list(seeds_tried),
        "dart_std": dart_std,
    }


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
    arrays, ends = episode_arrays(episodes, spec)
    for key, arr in arrays.items():
        image = key in spec and spec[key]["image"]
        chunks = (min(len(arr), 256 if image else 4096),) + arr.shape[1:]
        data.array(key, arr, chunks=chunks, overwrite=True)
    meta.array("episode_ends", ends, dtype=np.int64, overwrite=True)
    root.attrs.update(collection_record(env, seeds_tried, dart_std))


def write_lerobot_dataset(
    path: str,
    episodes: list[tuple[dict[str, list], list]],
    env: UR5Env,
    seeds_tried: tuple[int, int],
    dart_std: float = 0.0,
    version: str = "v3.0",
    video_codec: str = "av1",
) -> None:
    from .lerobot_dataset import write_lerobot  # pyarrow and PyAV: only a LeRobot collection needs them

    data, ends = episode_arrays(episodes, env.obs_spec)
    fps = env.control_hz
    if fps != int(fps):
        raise ValueError(f"a LeRobotDataset needs an integer fps; the control rate is {fps} Hz")
    write_lerobot(
        path,
        data,
        ends,
        env.obs_spec,
        int(fps),
        env.name.replace("_", " "),
        collection_record(env, seeds_tried, dart_std),
        version=version,
        video_codec=video_codec,
    )


def collect(
    task: str,
    episodes: int,
    out: str,
    images: bool = False,
    seed: int = 0,
    progress: bool = True,
    dart_std: float = 0.0,
    output_format: str = "zarr",
    lerobot_version: str = "v3.0",
    video_codec: str = "av1",
    **env_kwargs: Any,
) -> dict:
    """Collect `episodes` successful expert episodes into a zarr replay buffer, or with ``output_format``
    "lerobot" a LeRobotDataset; returns the expert's summary over all tries."""
    if output_format not in OUTPUT_FORMATS:
        raise ValueError(f"output_format must be one of {OUTPUT_FORMATS}, got {output_format!r}")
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
    if output_format == "lerobot":
        write_lerobot_dataset(out, kept, env, (seed, s), dart_std, lerobot_version, video_codec)
    else:
        write_zarr(out, kept, env, (seed, s), dart_std)
    return summarize(all_metrics)


def collect_dagger(
    task: str, episodes: int, out: str, policy: Any, aggregate_with: str, beta: float = 0.5, progress: bool = True
) -> dict:
    """One DAgger round: `episodes` episodes driven by `policy` (a client: ``predict`` and ``model_info``) and
    labelled by the expert, appended to the demonstrations in `aggregate_with`; returns the summary of the new
    episodes (the policy's success, mixed with the expert's chunks)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not 0.0 <= beta < 1.0:
        raise ValueError(f"beta must be in [0, 1), got {beta}")
    kept, attrs = read_episodes(aggregate_with)
    if attrs["task"] != task:
        raise ValueError(f"{aggregate_with} holds {attrs['task']} demonstrations, not {task}")
    first, end = attrs["seeds_tried"]
    info = policy.model_info()
    env = make(task, images=any(s["image"] for s in attrs["obs_spec"].values()))
    all_metrics = []
    for s in tqdm(range(end, end + episodes), desc=f"{task} DAgger", unit="ep", disable=not progress):
        obs, acts, m = dagger_episode(env, s, policy, info, beta)
        kept.append((obs, acts))
        all_metrics.append(m)
    env.close()
    write_zarr(out, kept, env, (first, end + episodes), attrs.get("dart_std", 0.0))
    zarr.open_group(out, mode="r+").attrs["dagger"] = {
        "model": f"{info.name}/{info.version}",
        "beta": beta,
        "episodes": episodes,
        "aggregated": aggregate_with,
    }
    return summarize(all_metrics)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.collect", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--out", required=True, help="output directory: a .zarr, or a LeRobotDataset (overwritten)")
    p.add_argument(
        "--format",
        choices=OUTPUT_FORMATS,
        default="zarr",
        help="zarr: Diffusion Policy's replay buffer (default); lerobot: a LeRobotDataset (parquet + mp4)",
    )
    p.add_argument("--lerobot-version", choices=["v3.0", "v2.1"], default="v3.0", help="with --format lerobot")
    p.add_argument(
        "--video-codec",
        choices=["av1", "h264"],
        default="av1",
        help="with --format lerobot: the cameras' codec (default av1, as LeRobot records)",
    )
    p.add_argument("--images", action="store_true", help="also record the scene and wrist cameras' RGB")
    p.add_argument("--image-size", type=int, default=96, help="camera frames are SIZE x SIZE (default 96)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--dart-std",
        type=float,
        default=0.0,
        help="execute each expert action with a DART perturbation of this std (action units, e.g. m); "
        "the recorded action stays the expert's (default 0: none)",
    )
    p.add_argument("--dagger-server", help="DAgger: the URL of a policy server whose policy drives")
    p.add_argument("--aggregate-with", help="DAgger: the demonstrations zarr the new episodes are appended to")
    p.add_argument(
        "--dagger-beta",
        type=float,
        default=0.5,
        help="DAgger: probability that the expert drives a chunk's worth of ticks (default 0.5)",
    )
    args = p.parse_args(argv)
    if (args.dagger_server is None) != (args.aggregate_with is None):
        p.error("--dagger-server and --aggregate-with go together")
    if args.dagger_server is not None and args.format != "zarr":
        p.error("DAgger appends to a zarr replay buffer; --format lerobot is for expert collections")
    if args.dagger_server is not None:
        with PolicyClient(args.dagger_server) as policy:
            summary = collect_dagger(args.task, args.episodes, args.out, policy, args.aggregate_with, args.dagger_beta)
        print(f"wrote {args.aggregate_with}'s episodes and {args.episodes} DAgger episodes to {args.out}")
        print(format_table({"policy (DAgger rollouts)": summary}))
        return 0
    if args.image_size < 16:
        p.error(f"--image-size must be at least 16, got {args.image_size}")
    summary = collect(
        args.task,
        args.episodes,
        args.out,
        images=args.images,
        seed=args.seed,
        dart_std=args.dart_std,
        output_format=args.format,
        lerobot_version=args.lerobot_version,
        video_codec=args.video_codec,
        image_size=args.image_size,
    )
    print(f"wrote {args.episodes} episodes to {args.out}")
    print(format_table({"expert": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
