"""Replicas for a fleet, from one replica's measured capacity (prints, asserts nothing).

    python -m bench.fleet_sizing results/few_step/capacity_teacher.csv [--robots 10 100 1000] [--cpus 2]
        [--csv results/scaling/sizing.csv]

The capacity CSV is ``bench.capacity``'s: one server of ``--cpus`` CPUs, N robots at 10 Hz, the p99 round trip
and whether any robot held. A replica's capacity C is the largest N with no hold and ``ok``. A fleet of R robots
needs ceil(R / C) replicas to carry the load and one more, so that when one replica dies the others still carry
it (the failover of ``bench.failover``). The expected p99 is the measured p99 at the load each replica carries
with one replica down (the next measured N at or above it). Each row also gives the Serve config's deployment
section that would serve it (``deploy/ray_serve.yaml``).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

from training.outputs import write_csv_rows


def sizing(rows: list[dict], robots: int, cpus: int) -> dict:
    ok = [r for r in rows if r["ok"] == "True" and int(r["holds"]) == 0]
    if not ok:
        raise SystemExit("the capacity CSV has no load that one server carried without a hold")
    capacity = max(int(r["robots"]) for r in ok)
    replicas = math.ceil(robots / capacity) + 1
    per_replica_down = math.ceil(robots / (replicas - 1))
    at = sorted((int(r["robots"]), float(r["p99_ms"])) for r in ok)
    p99 = next((p for n, p in at if n >= per_replica_down), at[-1][1])
    return {
        "robots": robots,
        "capacity_per_replica": capacity,
        "replicas": replicas,
        "cpus": replicas * cpus,
        "robots_per_replica": math.ceil(robots / replicas),
        "robots_per_replica_one_down": per_replica_down,
        "expected_p99_ms": p99,
        "serve_deployment": (
            f"autoscaling_config: {{min_replicas: {replicas}, max_replicas: {2 * replicas}, "
            f"target_ongoing_requests: 8}}, ray_actor_options: {{num_cpus: {cpus}}}"
        ),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.fleet_sizing", description=__doc__.split("\n\n")[0])
    p.add_argument("capacity_csv", type=Path)
    p.add_argument("--robots", type=int, nargs="+", default=[10, 100, 1000])
    p.add_argument("--cpus", type=int, default=2, help="CPUs of the server the capacity was measured on")
    p.add_argument("--csv", type=Path, default=None)
    a = p.parse_args(argv)
    with open(a.capacity_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    out = [sizing(rows, n, a.cpus) for n in a.robots]
    model = rows[0]["model"] if rows else "?"
    print(f"{model}: one {a.cpus}-CPU replica carries {out[0]['capacity_per_replica']} robots at 10 Hz")
    print(f"{'robots':>6} {'replicas':>8} {'CPUs':>5} {'p99 ms (one down)':>17}  Serve deployment")
    for r in out:
        print(
            f"{r['robots']:>6} {r['replicas']:>8} {r['cpus']:>5} {r['expected_p99_ms']:>17.0f}  {r['serve_deployment']}"
        )
    if a.csv:
        write_csv_rows(out, a.csv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
