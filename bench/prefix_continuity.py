"""Does an inpainted chunk continue a prefix the policy would not have chosen? (prints, asserts nothing)

    python -m bench.prefix_continuity --data peg_in_hole.zarr [BUNDLE_DIR] [--trials 40] [--shift 0.01 -0.01 0]

For observations from the dataset's last 10 episodes: the chunk from the observation 4 ticks earlier gives the
actions for ticks t .. t+2. Shifted by ``--shift`` (in the action's units), they are the prefix (d = 3) of a
request for the observation of tick t. Printed, as median and p90 over ``--trials``:
* the distance from the inpainted chunk's first free row to the last prefix row;
* the same distance for the plain chunk (same seed, no prefix);
* the demonstrations' own one-tick step, the scale of "continues".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import zarr

from client.protocol import executed_rows, prefix_rows
from devkit.servers import default_bundle_dir
from server.runtime import open_policy


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--data", required=True, help="the zarr dataset the policy was trained on")
    p.add_argument("--trials", type=int, default=40)
    p.add_argument("--shift", type=float, nargs="+", default=[0.01, -0.01, 0.0])
    a = p.parse_args(argv)
    pol = open_policy(a.bundle or default_bundle_dir(), intra_op_threads=1)
    b = pol.bundle
    root = zarr.open(a.data, "r")
    ends = root["meta/episode_ends"][:]
    act = root["data/action"][:]
    data = {k: root["data"][k][:] for k in b.obs_spec}
    starts = np.r_[0, ends[:-1]]
    step = np.linalg.norm(np.diff(act, axis=0), axis=1)
    within = np.ones(len(step), bool)
    within[ends[:-1] - 1] = False
    shift = np.asarray(a.shift, np.float32)
    d, steps, lead = 3, b.default_steps, 4
    rng = np.random.default_rng(0)
    inpainted, plain = [], []
    for trial in range(a.trials):
        e = rng.integers(len(ends) - 10, len(ends))
        s, en = starts[e], ends[e]
        t = rng.integers(s + lead + 2, en - 20)

        def obs_at(tt, s=s):
            return {k: data[k][[max(tt - 1, s), tt]][None] for k in b.obs_spec}

        old = executed_rows(
            pol.predict(obs_at(t - lead), pol.noise([trial], steps), steps)[0], b.n_obs_steps, b.n_action_steps
        )
        prefix = old[lead : lead + d] + shift
        noise = pol.noise([1000 + trial], steps)
        free = prefix_rows(b.n_obs_steps, d).stop
        inpainted.append(np.linalg.norm(pol.predict(obs_at(t), noise, steps, [prefix])[0][free] - prefix[-1]))
        plain.append(np.linalg.norm(pol.predict(obs_at(t), noise, steps)[0][free] - prefix[-1]))
    print(f"{b.name} v{b.version}, DDIM-{steps}, prefix d={d} shifted by {a.shift}, {a.trials} trials")
    for name, v in (
        ("demonstrations' one-tick step", step[within]),
        ("inpainted: first free row - last prefix row", np.asarray(inpainted)),
        ("plain: same row - last prefix row", np.asarray(plain)),
    ):
        print(f"{name:<46} median {np.median(v):.4f}  p90 {np.percentile(v, 90):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
