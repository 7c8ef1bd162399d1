"""Closed-loop success of a plain MLP regression (no diffusion, no chunks) fitted to demonstrations, for a choice
of input and target representation (prints, asserts nothing).

    python -m bench.regression_policy DEMOS.zarr --task candy_push [--regression-relative candies=ee_pos:2]
        [--regression-target-relative-to ee_pos] [--epochs 150] [--episodes 20] [--csv OUT] [--label L]

The regression of `bench/sensitivity.py --regression` (3 x 512 Mish, least squares, 2 observations) drives the
robot one action per tick on held-out seeds 1000...: a quick test of whether a representation lets any learner
close the loop, before paying for diffusion-policy training with it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import sim_robot
from bench.sensitivity import add_regression_options, regression_first_row, regression_options
from sim_robot.rollout import Episode
from sim_robot.run import write_summary_row
from training.evaluate.stats import wilson_interval


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demos")
    ap.add_argument("--task", required=True)
    ap.add_argument("--epochs", type=int, default=150)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1000, help="first held-out episode seed")
    ap.add_argument("--label", help="the row's name in --csv (default: the representation)")
    ap.add_argument("--csv", help="add this run's row to this CSV")
    add_regression_options(ap)
    a = ap.parse_args()
    env = sim_robot.make(a.task)
    opts = regression_options(a)
    first_row, fit = regression_first_row(a.demos, env.obs_spec, 2, a.epochs, **opts)
    rows = []
    for seed in range(a.seed, a.seed + a.episodes):
        ep = Episode(env, seed=seed, n_obs_steps=2)
        while not ep.done:
            stack = ep.obs_stack()
            if ep.tick(first_row({k: v[None] for k, v in stack.items()})[0]):
                break
        rows.append(ep.metrics)
    env.close()
    wins = sum(bool(m["success"]) for m in rows)
    lo, hi = wilson_interval(wins, len(rows))
    inputs = (
        "absolute" if opts["relative"] is None else f"+ {a.regression_relative} nearest first / {a.regression_range}"
    )
    target = f"relative to {opts['target_relative_to']}" if opts["target_relative_to"] else "absolute"
    row = {
        "label": a.label or f"inputs {inputs}; target {target}",
        "demos": Path(a.demos).name,
        "epochs": a.epochs,
        "episodes": len(rows),
        "success_rate_%": 100.0 * wins / len(rows),
        "success_ci95_lo": lo,
        "success_ci95_hi": hi,
        **{k: finite_mean([m[k] for m in rows]) for k in rows[0] if k != "success"},
    }
    print(f"MLP regression on {row['demos']} ({a.epochs} epochs, {fit}), inputs {inputs}, target {target}")
    print(f"  success {wins}/{len(rows)} = {row['success_rate_%']:.0f}% [{lo:.0f}, {hi:.0f}] on seeds {a.seed}...")
    if a.csv:
        write_summary_row(a.csv, row)


def finite_mean(values: list[float]) -> float:
    """Mean over the finite values (time_to_complete is NaN for a failed episode); NaN when there are none."""
    v = [x for x in values if np.isfinite(x)]
    return float(np.mean(v)) if v else float("nan")


if __name__ == "__main__":
    main()
