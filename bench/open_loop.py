"""Open-loop imitation error (prints, asserts nothing): a bundle's executed rows against the expert's own actions,
on the states of held-out expert episodes, and against a shadow expert on the states the policy itself reaches.

    python -m sim_robot.collect --task candy_push --episodes 8 --out heldout.zarr --seed 2000
    python -m bench.open_loop BUNDLE_DIR heldout.zarr [--every 3] [--closed-loop 5]

Every ``--every``-th tick of every episode, the bundle (through the server's runtime, DDIM at its default steps)
predicts a chunk from the expert's last ``n_obs_steps`` observations; its executed rows
(``client.protocol.executed_rows``) are compared with the actions the expert took next. Small open-loop errors
beside a failing closed loop point to compounding error rather than to a model that cannot fit the data.

``--closed-loop N``: N episodes (seeds 1000...) where the bundle drives (chunks of ``n_action_steps`` rows) and a
shadow expert, fed the same observations, says what it would command at every tick; the distance between the two
on the policy's own states is what DAgger trains away.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import zarr

import sim_robot
from client.protocol import ModelInfo, executed_rows
from server.bundle import read_bundle
from server.runtime import OrtPolicy
from sim_robot.collect import dagger_episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle")
    ap.add_argument("demos", help="a zarr of expert episodes the bundle was not trained on")
    ap.add_argument("--every", type=int, default=3, help="evaluate every k-th tick")
    ap.add_argument("--closed-loop", type=int, default=0, metavar="N", help="also N policy-driven episodes")
    ap.add_argument("--label", help="the row's name in --csv (default: the bundle's directory name)")
    ap.add_argument("--csv", help="append one row (median and p90 of each figure) to this CSV")
    a = ap.parse_args()
    b = read_bundle(a.bundle)
    policy = OrtPolicy(b, intra_op_threads=1)
    root = zarr.open(a.demos, mode="r")
    ends = root["meta/episode_ends"][:]
    starts = np.r_[0, ends[:-1]]
    data = {k: root["data"][k][:] for k in b.obs_spec}
    act = root["data/action"][:]
    to, n_act = b.n_obs_steps, b.n_action_steps
    rng = np.random.default_rng(0)
    first, rows_mean, step = [], [], []
    for s, e in zip(starts, ends):
        ticks = np.arange(s + to - 1, e - n_act, a.every)
        obs = {k: np.stack([data[k][t - to + 1 : t + 1] for t in ticks]) for k in b.obs_spec}
        seeds = [int(x) for x in rng.integers(0, 2**31, len(ticks))]
        chunks = policy.predict(obs, policy.noise(seeds, b.default_steps), b.default_steps)
        for chunk, t in zip(chunks, ticks):
            got, want = executed_rows(chunk, to, n_act), act[t : t + n_act]
            dist = np.linalg.norm(got - want, axis=1)
            first.append(dist[0])
            rows_mean.append(dist.mean())
            if "ee_pos" in data:
                step.append(np.linalg.norm(act[t] - data["ee_pos"][t, : act.shape[1]]))
    print(f"bundle {b.name}/{b.version}, {len(ends)} episodes, {len(first)} states (action units: m for the UR5 tasks)")
    rows = [("first executed row vs expert", first), ("mean over the executed rows", rows_mean)]
    if step:
        rows.append(("expert action - current position", step))
    if a.closed_loop:
        task = root.attrs["task"]
        rows.append(("executed rows vs shadow expert", shadow_expert_gap(policy, task, a.closed_loop)))
    stats = {}
    for name, v in rows:
        stats[name] = np.median(v), np.percentile(v, 90)
        print(f"  {name:36s} median {stats[name][0]:.4f}   p90 {stats[name][1]:.4f}")
    if a.csv:
        append_csv(a.csv, a.label or Path(a.bundle).name, Path(a.demos).name, stats)


def append_csv(path: str, label: str, demos: str, stats: dict[str, tuple[float, float]]) -> None:
    """One row per run; a figure that was not measured (no --closed-loop, no ee_pos) is left empty."""
    names = ["first executed row vs expert", "mean over the executed rows", "expert action - current position"]
    names.append("executed rows vs shadow expert")
    new = not Path(path).exists()
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["bundle", "demos"] + [f"{n} {q}" for n in names for q in ("median", "p90")])
        w.writerow([label, demos] + [f"{x:.5f}" if n in stats else "" for n in names for x in stats.get(n, (0, 0))])


class ServedRuntime:
    """The bundle's runtime behind the client's ``predict(obs_stack, seed=...)``, keeping the rows it hands out."""

    def __init__(self, policy: OrtPolicy):
        self.policy, self.rows = policy, []

    def predict(self, obs: dict[str, np.ndarray], seed: int) -> np.ndarray:
        b = self.policy.bundle
        stack = {k: v[None] for k, v in obs.items()}
        chunk = self.policy.predict(stack, self.policy.noise([seed], b.default_steps), b.default_steps)[0]
        self.rows.extend(executed_rows(chunk, b.n_obs_steps, b.n_action_steps))
        return chunk


def shadow_expert_gap(policy: OrtPolicy, task: str, episodes: int) -> list[float]:
    """Per tick of `episodes` policy-driven episodes (seeds 1000...): |executed row - what the expert would command
    from the same state|, from DAgger's own rollout (`dagger_episode` with beta 0: the policy drives every tick)."""
    env = sim_robot.make(task)
    info = ModelInfo.from_info(policy.bundle.meta)
    gaps, successes = [], 0
    for seed in range(1000, 1000 + episodes):
        served = ServedRuntime(policy)
        _, labels, metrics = dagger_episode(env, seed, served, info, beta=0.0)
        gaps.extend(np.linalg.norm(np.asarray(served.rows[: len(labels)]) - np.asarray(labels), axis=1).tolist())
        successes += metrics["success"]
    env.close()
    print(f"closed loop: {successes} of {episodes} policy-driven episodes succeeded, {len(gaps)} ticks")
    return gaps


if __name__ == "__main__":
    main()
