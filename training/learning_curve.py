"""Closed-loop success against training effort: evaluate every checkpoint of one training run.

    python -m training.learning_curve RUN_DIR --task candy_push [--episodes 20] [--seed 1000] \\
                                      [--out results/learning_curves] [--watch]

For each ``RUN_DIR/checkpoints/epoch_NNNN.pt`` (oldest first) the EMA weights are exported to a bundle
(``training.export``, parity-checked), served by ``uvicorn server.app:app`` on 127.0.0.1, and driven by
``python -m sim_robot.run --pace sync --json`` over ``--episodes`` held-out episode seeds (``--seed``,
``--seed + 1``, ...; refused when they overlap the seeds the dataset's demonstrations were collected from,
its ``seeds_tried`` attribute). Every checkpoint sees the same seeds. One row per checkpoint goes to
``OUT/<task>.csv``: epoch, gradient steps, training minutes so far, validation action MSE, success rate with its
95% Wilson interval, average jerk, time to complete, and the task's partial-progress metrics (every other
numeric episode metric: candies in goal, IoU and coverage, insertion depth); ``OUT/<task>.png`` plots them, and
``OUT/<task>.metrics.csv`` is the run's own ``metrics.csv`` (its whole validation curve, for
``training.compare``).

Rows already in the CSV are kept, so re-running (or ``--watch``, which polls while the run trains in the
background) only evaluates new checkpoints.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from server.launch import LocalServer
from training.data import collection_attrs
from training.evaluate.stats import wilson_interval
from training.evaluate.workspace import child_env, run_logged
from training.export import export
from training.outputs import pyplot, write_csv_rows

STANDARD_METRICS = ("success", "avg_jerk", "time_to_complete", "episode_time", "steps")
BASE_FIELDS = [
    "epoch",
    "step",
    "train_minutes",
    "val_action_mse",
    "episodes",
    "success_rate_%",
    "success_ci95_lo",
    "success_ci95_hi",
    "avg_jerk",
    "time_to_complete",
]


def checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(epoch, path) of every epoch_NNNN.pt, oldest first; NNNN counts finished epochs."""
    found = []
    for p in (run_dir / "checkpoints").glob("epoch_*.pt"):
        m = re.fullmatch(r"epoch_(\d+)\.pt", p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def training_progress(run_dir: Path) -> dict[int, dict]:
    """Finished epochs (1-based) -> step, cumulative training minutes and validation MSE, from metrics.csv."""
    out, minutes = {}, 0.0
    for r in csv.DictReader(open(run_dir / "metrics.csv")):
        minutes += float(r["seconds"] or 0.0) / 60.0
        val = float(r["val_action_mse"]) if r["val_action_mse"] not in ("", "nan") else float("nan")
        out[int(r["epoch"]) + 1] = {"step": int(r["step"]), "train_minutes": minutes, "val_action_mse": val}
    return out


def check_held_out(run_dir: Path, seed: int, episodes: int) -> None:
    config = json.loads((run_dir / "config.json").read_text())
    tried = collection_attrs(config["data"]["path"]).get("seeds_tried")
    if tried is None:
        raise SystemExit(
            f"{config['data']['path']} does not record its seeds_tried; cannot prove the evaluation "
            "seeds are held out (re-collect it with python -m sim_robot.collect)"
        )
    lo, hi = tried
    if seed < hi and seed + episodes > lo:
        raise SystemExit(
            f"evaluation seeds {seed}..{seed + episodes - 1} overlap the demonstrations' seeds "
            f"{lo}..{hi - 1}: pick --seed >= {hi}"
        )


def sync_episodes(url: str, task: str, episodes: int, seed: int, work: Path, extra: tuple[str, ...] = ()) -> dict:
    """``sim_robot.run --pace sync --json`` on seeds ``seed .. seed + episodes - 1`` against the server at ``url``;
    returns its JSON (per-episode records, summary, latency; ``work`` gets the file and the log)."""
    out = work / "eval.json"
    cmd = [
        sys.executable,
        "-m",
        "sim_robot.run",
        "--server",
        url,
        "--task",
        task,
        "--pace",
        "sync",
        "--episodes",
        str(episodes),
        "--seed",
        str(seed),
        *extra,
        "--json",
        str(out),
    ]
    run_logged(cmd, work / "run.log", child_env())
    return json.loads(out.read_text())


def evaluate_checkpoint(
    run_dir: Path,
    ckpt: Path,
    task: str,
    episodes: int,
    seed: int,
    steps: int | None,
    eps_scale: float | None,
    work: Path,
    n_action_steps: int | None = None,
) -> dict:
    """Export, serve and run ``episodes`` sync-paced episodes (``n_action_steps`` rows per chunk, default: the
    bundle's); returns the per-checkpoint row (metrics part)."""
    models = work / ckpt.stem / "models"
    export(run_dir, models / task / "1", ckpt, default_steps=steps, sample_eps_scale=eps_scale)
    log = work / ckpt.stem / "server.log"
    with LocalServer(models, log.parent, zenoh=False, env=child_env(), log_path=log) as srv:
        extra = ("--n-action-steps", str(n_action_steps)) if n_action_steps else ()
        eps = sync_episodes(srv.url, task, episodes, seed, work / ckpt.stem, extra)["episodes"]
    wins = sum(bool(e["metrics"]["success"]) for e in eps)
    lo, hi = wilson_interval(wins, len(eps))

    def mean(key: str) -> float:
        v = [
            e["metrics"][key]
            for e in eps
            if isinstance(e["metrics"].get(key), (int, float))
            and not isinstance(e["metrics"][key], bool)
            and math.isfinite(e["metrics"][key])
        ]
        return float(np.mean(v)) if v else float("nan")

    row = {
        "episodes": len(eps),
        "success_rate_%": 100.0 * wins / len(eps),
        "success_ci95_lo": lo,
        "success_ci95_hi": hi,
        "avg_jerk": mean("avg_jerk"),
        "time_to_complete": mean("time_to_complete"),
    }
    extra = sorted(
        {
            k
            for e in eps
            for k, v in e["metrics"].items()
            if k not in STANDARD_METRICS and isinstance(v, (int, float)) and not isinstance(v, bool)
        }
    )
    row.update({k: mean(k) for k in extra})
    return row


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [{k: (float(v) if k != "epoch" else int(v)) for k, v in r.items()} for r in csv.DictReader(open(path))]


def write_rows(rows: list[dict], path: Path) -> None:
    fields = BASE_FIELDS + sorted({k for r in rows for k in r} - set(BASE_FIELDS))
    write_csv_rows(sorted(rows, key=lambda r: r["epoch"]), path, fields)


def plot(rows: list[dict], path: Path, title: str) -> None:
    plt = pyplot()

    rows = sorted(rows, key=lambda r: r["epoch"])
    x = [r["train_minutes"] for r in rows]
    progress = [k for k in rows[0] if k not in BASE_FIELDS]
    fig, axes = plt.subplots(1, 2 + len(progress[:1]), figsize=(5 * (2 + len(progress[:1])), 3.8))
    ax = axes[0]
    ax.plot(x, [r["success_rate_%"] for r in rows], marker="o")
    ax.fill_between(x, [r["success_ci95_lo"] for r in rows], [r["success_ci95_hi"] for r in rows], alpha=0.2)
    ax.set_ylim(-2, 102), ax.set_ylabel(f"success % ({int(rows[0]['episodes'])} held-out seeds, 95% CI)")
    axes[1].plot(x, [r["val_action_mse"] for r in rows], marker="o", color="C1")
    axes[1].set_yscale("log"), axes[1].set_ylabel("validation action MSE (normalised)")
    if progress:
        axes[2].plot(x, [r[progress[0]] for r in rows], marker="o", color="C2")
        axes[2].set_ylabel(progress[0].replace("_", " "))
    for a in axes:
        a.set_xlabel("training minutes (2-core CPU)"), a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m training.learning_curve", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="first held-out episode seed")
    p.add_argument("--num-inference-steps", type=int, default=None, help="default: the run's")
    p.add_argument("--sample-eps-scale", type=float, default=None, help="sampler eps multiplier (default: the run's)")
    p.add_argument(
        "--n-action-steps", type=int, default=None, help="chunk rows executed per chunk (default: the bundle's)"
    )
    p.add_argument("--name", default=None, help="CSV/PNG stem (default: the task)")
    p.add_argument("--out", type=Path, default=Path("results/learning_curves"))
    p.add_argument(
        "--every",
        type=int,
        default=1,
        help="evaluate checkpoints whose epoch is a multiple of this (and the last epoch)",
    )
    p.add_argument("--watch", action="store_true", help="keep evaluating new checkpoints until the run's last epoch")
    p.add_argument("--poll-s", type=float, default=30.0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    config = a.run_dir / "config.json"
    while a.watch and not config.exists():  # started beside a training run that has not written its config yet
        time.sleep(a.poll_s)
    if not config.exists():
        raise SystemExit(f"{a.run_dir}: no config.json, not a training run directory (training.train --out)")
    check_held_out(a.run_dir, a.seed, a.episodes)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = a.name or a.task
    csv_path, png_path = a.out / f"{stem}.csv", a.out / f"{stem}.png"
    rows = read_rows(csv_path)
    last_epoch = json.loads(config.read_text())["train"]["epochs"]
    title = f"{a.task}: {a.run_dir.name}" + (f", sampler eps x{a.sample_eps_scale:g}" if a.sample_eps_scale else "")
    with tempfile.TemporaryDirectory(prefix="curve-") as tmp:
        while True:
            done = {r["epoch"] for r in rows}
            todo = [
                (e, p) for e, p in checkpoints(a.run_dir) if e not in done and (e % a.every == 0 or e == last_epoch)
            ]
            for epoch, ckpt in tqdm(todo, desc=f"{a.task} checkpoints", unit="ckpt", disable=not todo):
                prog = training_progress(a.run_dir)[epoch]
                row = {
                    "epoch": epoch,
                    **prog,
                    **evaluate_checkpoint(
                        a.run_dir,
                        ckpt,
                        a.task,
                        a.episodes,
                        a.seed,
                        a.num_inference_steps,
                        a.sample_eps_scale,
                        Path(tmp),
                        a.n_action_steps,
                    ),
                }
                rows.append(row)
                write_rows(rows, csv_path)
                plot(rows, png_path, title)
                tqdm.write(
                    f"epoch {epoch:4d}  step {row['step']:6.0f}  {row['train_minutes']:6.1f} min  "
                    f"val {row['val_action_mse']:.4f}  success {row['success_rate_%']:5.1f}%"
                )
            if not a.watch or any(r["epoch"] >= last_epoch for r in rows):
                break
            time.sleep(a.poll_s)
    shutil.copyfile(a.run_dir / "metrics.csv", a.out / f"{stem}.metrics.csv")
    if not rows:
        print(f"{a.run_dir}: no checkpoints yet")
        return 1
    print(f"\n{'epoch':>5} {'step':>7} {'minutes':>8} {'val MSE':>8} {'success %':>10}  95% CI")
    for r in sorted(rows, key=lambda r: r["epoch"]):
        print(
            f"{r['epoch']:>5} {r['step']:>7.0f} {r['train_minutes']:>8.1f} {r['val_action_mse']:>8.4f} "
            f"{r['success_rate_%']:>10.1f}  [{r['success_ci95_lo']:.0f}, {r['success_ci95_hi']:.0f}]"
        )
    print(f"wrote {csv_path}, {png_path} and {stem}.metrics.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
