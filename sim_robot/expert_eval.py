"""The scripted expert's own table on a range of episode seeds (its success, coverage, jerk, time to complete).

It runs the expert as `collect` does, on seeds SEED .. SEED + EPISODES - 1, every episode kept:

    python -m sim_robot.expert_eval --task pusht --seed 1000 --episodes 50 --episodes-csv EPISODES.csv
"""

from __future__ import annotations

import argparse
import sys

from tqdm import tqdm

from . import TASKS, make
from .collect import expert_episode
from .metrics import format_table, summarize
from .run import episode_row, write_labelled_rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.expert_eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--seed", type=int, required=True, help="the first episode seed")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--episodes-csv", help="write one row per episode (label 'expert') to this CSV")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    env = make(args.task)
    rows, metrics = [], []
    for i in tqdm(range(args.episodes), desc=f"{args.task} expert", unit="ep"):
        _, _, m = expert_episode(env, args.seed + i)
        metrics.append(m)
        rows.append(episode_row(i, args.seed + i, m))
    env.close()
    if args.episodes_csv:
        write_labelled_rows(args.episodes_csv, [{"label": "expert", "task": args.task, **r} for r in rows])
        print(f"wrote {len(rows)} episode rows of {args.episodes_csv}")
    print(format_table({f"expert, seeds {args.seed}-{args.seed + args.episodes - 1}": summarize(metrics)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
