"""Two labels of a per-episode CSV (``sim_robot.run --episodes-csv``), compared episode seed by episode seed.

    python -m training.paired results/image/peg_in_hole_rgb_jpeg_episodes.csv --a raw --b jpeg90
    python -m training.paired results/image/dp_vs_dpag_episodes.csv --a dp --b dpag --training-seeds 0 1 2

Prints each label's success rate with its 95% Wilson interval and the paired difference b - a in points with a
95% interval from a bootstrap over the episode seeds both labels ran (10,000 resamples, fixed generator), and the
discordant pairs (seeds where exactly one succeeded).

With ``--training-seeds``, the labels are ``A_sK`` and ``B_sK``, one pair per training seed K (the pair shares
data, schedule, sampler and seed): each pair as above, then the mean difference over training seeds with its 95%
paired-t interval over seeds and a 95% bootstrap over seeds and episodes.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from training.evaluate.stats import (
    bootstrap_difference,
    bootstrap_over_seeds_and_episodes,
    paired_t_interval,
    wilson_interval,
)


def read_episodes(path: Path) -> dict[str, dict[int, dict]]:
    """label -> episode seed -> row of a per-episode CSV (``sim_robot.run --episodes-csv``); a later row of a
    label and seed replaces an earlier one."""
    out: dict[str, dict[int, dict]] = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            out.setdefault(r["label"], {})[int(r["seed"])] = r
    return out


def column(rows: dict[int, dict], seeds: list[int], key: str) -> np.ndarray:
    """One label's ``key`` on ``seeds``: success as 0/1, any other column as floats."""
    if key == "success":
        return np.array([rows[s]["success"] == "True" for s in seeds], float)
    return np.array([float(rows[s][key]) for s in seeds])


def pair(
    table: dict[str, dict[int, dict]], a: str, b: str, key: str = "success"
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Labels ``a`` and ``b``'s ``key`` on the episode seeds both ran, in seed order, and those seeds."""
    for label in (a, b):
        if label not in table:
            raise KeyError(f"no episodes labelled {label!r}")
    seeds = sorted(set(table[a]) & set(table[b]))
    return column(table[a], seeds, key), column(table[b], seeds, key), seeds


def paired_successes(path: Path, a: str, b: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Success (0/1) of labels ``a`` and ``b`` on the episode seeds both ran, in seed order."""
    try:
        xa, xb, seeds = pair(read_episodes(path), a, b)
    except KeyError as e:
        raise SystemExit(f"{path}: {e.args[0]}") from None
    if not seeds:
        raise SystemExit(f"{path}: {a!r} and {b!r} share no episode seed")
    return xa, xb, seeds


def compare(path: Path, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """Print one pair of labels, episode seed by episode seed; return their successes."""
    xa, xb, seeds = paired_successes(path, a, b)
    print(f"{len(seeds)} episode seeds run by both ({seeds[0]}-{seeds[-1]})\n")
    print(f"{'label':<16} {'success %':>10} {'95% CI':>14}")
    for label, x in ((a, xa), (b, xb)):
        lo, hi = wilson_interval(int(x.sum()), len(x))
        print(f"{label:<16} {100 * x.mean():>10.1f} {f'[{lo:.0f}, {hi:.0f}]':>14}")
    lo, hi = bootstrap_difference(xa, xb)
    only_a, only_b = int(((xa == 1) & (xb == 0)).sum()), int(((xa == 0) & (xb == 1)).sum())
    print(f"\n{b} - {a}: {100 * (xb - xa).mean():+.1f} points, 95% CI [{lo:+.1f}, {hi:+.1f}] (paired bootstrap)")
    print(f"discordant seeds: {only_a} only {a}, {only_b} only {b}")
    return xa, xb


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.paired", description=__doc__.split("\n\n")[0])
    p.add_argument("csv", type=Path)
    p.add_argument("--a", required=True, help="the reference label")
    p.add_argument("--b", required=True, help="the label compared with it")
    p.add_argument("--training-seeds", type=int, nargs="+", help="compare A_sK with B_sK for each K")
    args = p.parse_args(argv)
    if not args.training_seeds:
        compare(args.csv, args.a, args.b)
        return 0
    pairs = []
    for k in args.training_seeds:
        print(f"--- training seed {k}")
        pairs.append(compare(args.csv, f"{args.a}_s{k}", f"{args.b}_s{k}"))
        print()
    diffs = [100 * (xb - xa).mean() for xa, xb in pairs]
    mean, t_lo, t_hi = paired_t_interval(diffs)
    b_lo, b_hi = bootstrap_over_seeds_and_episodes(pairs)
    print(f"{'training seed':>13} {args.a + ' %':>9} {args.b + ' %':>9} {'difference':>11}")
    for k, (xa, xb), d in zip(args.training_seeds, pairs, diffs):
        print(f"{k:>13} {100 * xa.mean():>9.1f} {100 * xb.mean():>9.1f} {d:>+11.1f}")
    print(
        f"\n{args.b} - {args.a} over {len(pairs)} training seeds: {mean:+.1f} points; "
        f"95% CI [{t_lo:+.1f}, {t_hi:+.1f}] (paired t over seeds), "
        f"[{b_lo:+.1f}, {b_hi:+.1f}] (bootstrap over seeds and episodes)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
