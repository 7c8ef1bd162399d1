"""How off-centre the candy_push expert's pushes get, and how much its labels correct (prints, asserts nothing).

    python -m bench.push_offsets [--dart-std 0.003] [--episodes 6] [--csv results/ablations/candy_push_offsets.csv]

On the ticks of expert episodes (seeds 2000...; with ``--dart-std`` executed under the DART perturbation of
`sim_robot.collect`) where the expert is pushing, the candy's lateral offset from the pusher (across the push
line) and the lateral part of the expert's command relative to the pusher: the correction a policy has to
learn. A slope near 1 with a high R^2 says the label corrects the offset; offsets far below the demonstrator's
own noise say the data hardly show it.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

import sim_robot
from sim_robot.collect import DartPerturbation
from sim_robot.rollout import Episode
from training.outputs import write_csv_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dart-std", type=float, default=0.0)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--csv", help="add this run's row to this CSV")
    a = ap.parse_args()
    env = sim_robot.make("candy_push")
    offsets, corrections = [], []
    for seed in range(2000, 2000 + a.episodes):
        expert = env.make_expert(seed)
        perturb = DartPerturbation(a.dart_std, env.action_dim, seed) if a.dart_std > 0 else None
        ep = Episode(env, seed=seed, n_obs_steps=1)
        while not ep.done:
            action = np.asarray(expert.act(ep.obs), dtype=float)
            if expert.pushing:
                pusher = np.asarray(ep.obs["ee_pos"], dtype=float)[:2]
                active, d = expert.push_axis(ep.obs)
                candy = np.asarray(ep.obs["candies"], dtype=float).reshape(-1, 2)[active]
                across = np.array([-d[1], d[0]])
                offsets.append(float(np.dot(candy - pusher, across)))
                corrections.append(float(np.dot(action - pusher, across)))
            if ep.tick(action if perturb is None else perturb(action)):
                break
    env.close()
    x, y = np.array(offsets), np.array(corrections)
    slope = float(np.polyfit(x, y, 1)[0])
    row = {
        "dart_std_m": a.dart_std,
        "episodes": a.episodes,
        "push_ticks": len(x),
        "offset_median_mm": float(np.median(np.abs(x)) * 1e3),
        "offset_p90_mm": float(np.percentile(np.abs(x), 90) * 1e3),
        "correction_median_mm": float(np.median(np.abs(y)) * 1e3),
        "correction_p90_mm": float(np.percentile(np.abs(y), 90) * 1e3),
        "slope": slope,
        "r2": float(np.corrcoef(x, y)[0, 1] ** 2),
    }
    print(
        f"DART std {a.dart_std * 1e3:.1f} mm, {len(x)} push ticks: lateral offset {row['offset_median_mm']:.2f} mm"
        f" (p90 {row['offset_p90_mm']:.2f}), the label's correction {row['correction_median_mm']:.2f} mm"
        f" (p90 {row['correction_p90_mm']:.2f}); correction on offset: slope {slope:.2f}, R^2 {row['r2']:.2f}"
    )
    if a.csv:
        rows = []
        if Path(a.csv).exists():
            with open(a.csv, newline="") as f:
                rows = [r for r in csv.DictReader(f) if float(r["dart_std_m"]) != a.dart_std]
        write_csv_rows(rows + [row], a.csv)


if __name__ == "__main__":
    main()
