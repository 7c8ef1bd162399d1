"""Score one bundle in closed loop: serve it on 127.0.0.1 and run `sim_robot.run --pace sync` against it.

    python -m sim_robot.score models/pusht_kp/dp_s0/1 --task pusht --seed 2050 --episodes 50 \\
        --episodes-csv results/pusht/pusht_kp_episodes.csv --label dp_s0 [--rescore REASON]

The bundle directory is MODELS_DIR/NAME/VERSION; the server serves MODELS_DIR/NAME's versions only. Every scoring
goes into the ledger (sim_robot.ledger), which refuses a bundle's second scoring on the final seeds without
``--rescore``.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from server.launch import LocalServer

from . import TASKS
from . import run as run_cli


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_robot.score", description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", type=Path, help="a bundle directory, MODELS_DIR/NAME/VERSION")
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--label", required=True)
    p.add_argument("--episodes-csv", required=True)
    p.add_argument("--rescore", default=None, metavar="REASON")
    args = p.parse_args(argv)
    bundle = args.bundle.resolve()
    if not (bundle / "model.json").exists():
        p.error(f"{bundle} holds no model.json: give a bundle directory, MODELS_DIR/NAME/VERSION")
    with tempfile.TemporaryDirectory(prefix="dpag-score-") as tmp:
        models = Path(tmp) / "models"
        shutil.copytree(bundle, models / bundle.parent.name / bundle.name)
        with LocalServer(models, Path(tmp), zenoh=False, env={"DPAG_ORT_INTRA_THREADS": "1"}) as srv:
            extra = ["--rescore", args.rescore] if args.rescore else []
            return run_cli.main(
                [
                    "--server", srv.url, "--task", args.task, "--pace", "sync",
                    "--seed", str(args.seed), "--episodes", str(args.episodes),
                    "--label", args.label, "--episodes-csv", args.episodes_csv, *extra,
                ]
            )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
