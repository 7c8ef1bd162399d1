"""Asynchronous chunk execution under latency: synchronous, naive async, ACT temporal ensembling, LeRobot's
weighted average and prefix inpainting (real-time chunking), on a trained policy in the simulator.

    python -m bench.async_exec [BUNDLE_DIR] [--task peg_in_hole] [--delays 0 1 2 4] [--episodes 20] \\
                               [--seed 1000] [--out results/async_exec]

One ``uvicorn server.app:app`` serves the bundle (default: the embedded default). Every asynchronous method is
the real ``client.ActionChunker`` over ``client.PolicyClient``, run by ``sim_robot.rollout.run_delayed_episode``:
the robot never waits, and the answer to a request sent in tick k is usable from tick k + 1 + d (d ticks of
reply latency, 100 ms each at 10 Hz, counted in simulated ticks so that the result does not depend on this
machine's speed). "synchronous" is ``run_episode``: the simulation waits for every chunk (no latency at all).

Methods (all with the bundle's n_action_steps, next request when n_action_steps // 2 actions are left):
naive (switch to the newest chunk, drop the stale actions), ensemble (ACT, m = 0.01), weighted (LeRobot's
weighted_average: 0.3 old + 0.7 new where chunks overlap), inpaint (the request carries the d + 1 actions the
robot still executes from its chunk; the server inpaints them).

Writes ``OUT/<task>_episodes.csv`` (one row per episode), ``OUT/<task>.csv`` (mean and std per cell) and
``OUT/<task>.png``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import sim_robot
from client import ActionChunker, PolicyClient
from devkit.servers import default_bundle_dir, serving
from server.bundle import read_bundle
from sim_robot.rollout import TickDelayedPolicy, run_delayed_episode, run_episode
from training.evaluate.stats import wilson_interval
from training.outputs import pyplot, write_csv_rows

REPO = Path(__file__).resolve().parents[1]

METHODS = ("naive", "ensemble", "weighted", "inpaint")


def chunker_for(method: str, policy, n_action_steps: int, n_obs_steps: int, hz: float, d: int) -> ActionChunker:
    kw = {
        "ensemble": {"ensemble_m": 0.01},
        "weighted": {"blend_new": 0.7},
        "inpaint": {"inpaint": True, "prefix_ticks": d + 1},
    }.get(method, {})
    return ActionChunker(policy, n_action_steps, hz, n_obs_steps=n_obs_steps, max_wait_s=0.0, **kw)


def summarise(rows: list[dict]) -> list[dict]:
    cells = {}
    for r in rows:
        cells.setdefault((r["method"], r["delay_ticks"]), []).append(r)
    out = []
    for (method, d), rs in cells.items():
        wins = sum(r["success"] for r in rs)
        lo, hi = wilson_interval(wins, len(rs))

        def ms(key, rs=rs):
            v = np.array([r[key] for r in rs if r[key] is not None and math.isfinite(r[key])], float)
            return (float(v.mean()), float(v.std())) if v.size else (float("nan"), float("nan"))

        jerk, ttc, hold = ms("avg_jerk"), ms("time_to_complete"), ms("hold_ticks")
        out.append(
            {
                "method": method,
                "delay_ticks": d,
                "delay_ms": d * 100,
                "episodes": len(rs),
                "success_rate_%": 100.0 * wins / len(rs),
                "success_ci95_lo": lo,
                "success_ci95_hi": hi,
                "avg_jerk_mean": jerk[0],
                "avg_jerk_std": jerk[1],
                "time_to_complete_mean": ttc[0],
                "time_to_complete_std": ttc[1],
                "hold_ticks_mean": hold[0],
            }
        )
    return out


def plot(summary: list[dict], path: Path, title: str) -> None:
    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    sync = [r for r in summary if r["method"] == "synchronous"]
    for m in METHODS:
        rs = sorted((r for r in summary if r["method"] == m), key=lambda r: r["delay_ticks"])
        x = [r["delay_ms"] for r in rs]
        axes[0].plot(x, [r["success_rate_%"] for r in rs], marker="o", label=m)
        axes[1].errorbar(
            x, [r["avg_jerk_mean"] for r in rs], [r["avg_jerk_std"] for r in rs], marker="o", capsize=3, label=m
        )
        axes[2].errorbar(
            x,
            [r["time_to_complete_mean"] for r in rs],
            [r["time_to_complete_std"] for r in rs],
            marker="o",
            capsize=3,
            label=m,
        )
    for ax, key in zip(axes, ("success_rate_%", "avg_jerk_mean", "time_to_complete_mean")):
        if sync:
            ax.axhline(sync[0][key], color="k", ls="--", lw=1, label="synchronous (robot waits)")
        ax.set_xlabel("reply latency (ms, in 100 ms ticks)"), ax.grid(alpha=0.3)
    axes[0].set_ylabel("success %"), axes[0].set_ylim(-2, 102)
    axes[1].set_ylabel("average jerk (mean +- std)"), axes[2].set_ylabel("time to complete, s (successes)")
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle", nargs="?", type=Path, default=None)
    p.add_argument("--task", default=None, help="default: the bundle's name")
    p.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2, 4], help="reply latency in control ticks")
    p.add_argument("--methods", nargs="+", default=["synchronous", *METHODS])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="first held-out episode seed")
    p.add_argument("--out", type=Path, default=REPO / "results" / "async_exec")
    a = p.parse_args(argv)
    bundle_dir = (a.bundle or default_bundle_dir()).resolve()
    b = read_bundle(bundle_dir)
    task = a.task or b.name
    env = sim_robot.make(task)
    cells = [("synchronous", 0)] if "synchronous" in a.methods else []
    cells += [(m, d) for d in a.delays for m in METHODS if m in a.methods]
    rows = []
    t0 = time.perf_counter()
    with serving(bundle_dir, zenoh=False) as srv:
        client = PolicyClient(srv.url, timeout_s=30)
        bar = tqdm(total=len(cells) * a.episodes, desc=f"{task} async execution", unit="ep")
        for method, d in cells:
            delayed = TickDelayedPolicy(client, d)
            chunker = (
                None
                if method == "synchronous"
                else chunker_for(method, delayed, b.n_action_steps, b.n_obs_steps, env.control_hz, d)
            )
            for i in range(a.episodes):
                seed = a.seed + i
                if chunker is None:
                    m = run_episode(env, client, seed=seed, n_obs_steps=b.n_obs_steps, n_action_steps=b.n_action_steps)
                    holds = 0
                else:
                    m = run_delayed_episode(env, chunker, delayed, seed)
                    holds = m["chunker"]["hold_ticks"] + m["chunker"]["none_ticks"]
                rows.append(
                    {
                        "method": method,
                        "delay_ticks": d,
                        "seed": seed,
                        "success": bool(m["success"]),
                        "avg_jerk": float(m["avg_jerk"]),
                        "time_to_complete": float(m["time_to_complete"])
                        if m.get("time_to_complete") is not None
                        else float("nan"),
                        "hold_ticks": holds,
                    }
                )
                bar.update()
            if chunker is not None:
                chunker.close()
        bar.close()
    a.out.mkdir(parents=True, exist_ok=True)
    write_csv_rows(rows, a.out / f"{task}_episodes.csv")
    summary = summarise(rows)
    write_csv_rows(summary, a.out / f"{task}.csv")
    plot(summary, a.out / f"{task}.png", f"{task}: {b.name} v{b.version}, {a.episodes} held-out seeds from {a.seed}")
    print(f"\n{task}, {b.name} v{b.version}: {a.episodes} held-out seeds per cell ({time.perf_counter() - t0:.0f} s)")
    print(f"{'method':>12} {'delay':>6} {'success %':>10} {'95% CI':>10} {'jerk':>14} {'t done s':>12} {'holds':>6}")
    for r in summary:
        print(
            f"{r['method']:>12} {r['delay_ms']:>4}ms {r['success_rate_%']:>10.0f} "
            f"{'[{:.0f}, {:.0f}]'.format(r['success_ci95_lo'], r['success_ci95_hi']):>10} "
            f"{r['avg_jerk_mean']:>7.2f}+-{r['avg_jerk_std']:<5.2f} {r['time_to_complete_mean']:>6.2f}+-"
            f"{r['time_to_complete_std']:<4.2f} {r['hold_ticks_mean']:>6.1f}"
        )
    print(f"wrote {a.out / (task + '.csv')}, {a.out / (task + '_episodes.csv')} and {a.out / (task + '.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
