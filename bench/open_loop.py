"""Open-loop imitation error (prints, asserts nothing): a bundle's executed rows against the expert's own actions,
on the states of held-out expert episodes.

    python -m sim_robot.collect --task candy_push --episodes 8 --out heldout.zarr --seed 2000
    python bench/open_loop.py BUNDLE_DIR heldout.zarr [--every 3]

Every ``--every``-th tick of every episode, the bundle (through the server's runtime, DDIM at its default steps)
predicts a chunk from the expert's last ``n_obs_steps`` observations; its executed rows
(``client.protocol.executed_rows``) are compared with the actions the expert took next. Small open-loop errors
beside a failing closed loop point to compounding error rather than to a model that cannot fit the data.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import zarr

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from client.protocol import executed_rows  # noqa: E402
from server.bundle import read_bundle  # noqa: E402
from server.runtime import OrtPolicy  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle")
    ap.add_argument("demos", help="a zarr of expert episodes the bundle was not trained on")
    ap.add_argument("--every", type=int, default=3, help="evaluate every k-th tick")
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
    rows = [("first executed row vs expert", first), (f"mean over the {n_act} executed rows", rows_mean)]
    if step:
        rows.append(("expert action - current position", step))
    for name, v in rows:
        v = np.asarray(v)
        print(f"  {name:36s} median {np.median(v):.4f}   p90 {np.percentile(v, 90):.4f}")


if __name__ == "__main__":
    main()
