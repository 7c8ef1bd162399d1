"""Denoising steps against closed-loop success and chunk latency, for one bundle (prints a table, writes a CSV).

    python -m bench.denoise_steps [BUNDLE_DIR] [--task peg_in_hole] [--steps 4 8 16 100] [--episodes 20] \\
                                  [--seed 1000] [--out results/denoise_steps]

BUNDLE_DIR defaults to the embedded default bundle. One ``uvicorn server.app:app`` serves it (HTTP,
1 ORT thread); for each step count ``python -m sim_robot.run --pace sync --num-inference-steps S`` runs the
same ``--episodes`` held-out seeds (from ``--seed``; the default bundle's demonstrations used seeds 0..n). A step
count equal to the scheduler's ``num_train_timesteps`` is DDPM, fewer is DDIM. Reported per step count: success
with its Wilson 95% interval, average jerk, time to complete, and the chunk's server-side inference p50/p99.
Writes ``OUT/<bundle name>.csv``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path

from devkit.servers import default_bundle_dir, serving
from server.bundle import read_bundle
from training.evaluate.stats import wilson_interval
from training.learning_curve import sync_episodes

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--task", default=None, help="default: the bundle's name")
    p.add_argument("--steps", type=int, nargs="+", default=[4, 8, 16, 100])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--out", type=Path, default=REPO / "results" / "denoise_steps")
    a = p.parse_args(argv)
    bundle_dir = (a.bundle or default_bundle_dir()).resolve()
    b = read_bundle(bundle_dir)
    task = a.task or b.name
    rows = []
    with serving(bundle_dir, zenoh=False) as srv, tempfile.TemporaryDirectory(prefix="steps-") as tmp:
        for steps in a.steps:
            res = sync_episodes(srv.url, task, a.episodes, a.seed, Path(tmp), ("--num-inference-steps", str(steps)))
            eps, s = res["episodes"], res["summary"]
            wins = sum(bool(e["metrics"]["success"]) for e in eps)
            lo, hi = wilson_interval(wins, len(eps))
            rows.append(
                {
                    "steps": steps,
                    "sampler": "DDPM" if steps == b.num_train_timesteps else "DDIM",
                    "episodes": len(eps),
                    "success_rate_%": 100.0 * wins / len(eps),
                    "success_ci95_lo": lo,
                    "success_ci95_hi": hi,
                    "avg_jerk": s["avg_jerk"],
                    "time_to_complete": s["time_to_complete"],
                    "infer_p50_ms": s["infer_p50_ms"],
                    "infer_p99_ms": s["infer_p99_ms"],
                }
            )
            r = rows[-1]
            print(
                f"{r['sampler']}-{steps}: success {r['success_rate_%']:.0f}% [{lo:.0f}, {hi:.0f}], "
                f"inference p50 {r['infer_p50_ms']:.1f} ms",
                flush=True,
            )
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / f"{b.name}.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()})
    print(f"\n{b.name} v{b.version} on {task}, {a.episodes} held-out seeds from {a.seed}, --pace sync")
    print(
        f"{'sampler':>9} {'success %':>10} {'95% CI':>10} {'jerk':>7} {'t done s':>9} {'infer p50 ms':>13} "
        f"{'p99 ms':>7}"
    )
    for r in rows:
        print(
            f"{r['sampler'] + '-' + str(r['steps']):>9} {r['success_rate_%']:>10.0f} "
            f"{'[{:.0f}, {:.0f}]'.format(r['success_ci95_lo'], r['success_ci95_hi']):>10} {r['avg_jerk']:>7.2f} "
            f"{r['time_to_complete']:>9.2f} {r['infer_p50_ms']:>13.1f} {r['infer_p99_ms']:>7.1f}"
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
