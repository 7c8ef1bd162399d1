"""OUT's layout and the subprocess steps (collect, train, export, serve, evaluate), the plan and the CLI."""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from server.launch import LocalServer
from training.evaluate.plots import plot_ablation, plot_success_jerk, plot_trajectories, plot_val_mse
from training.evaluate.stats import (
    METHODS,
    aggregate,
    load_run,
    markdown_table,
    thresholds,
    verdicts,
    write_csv,
    write_runs_csv,
)

REPO = Path(__file__).resolve().parents[2]
TASKS = ("painting", "candy_push", "peg_in_hole", "candy_push_dynamic")

# variant name -> train CLI flags on top of the shared ones. "dp" and "dpag" are the compared methods.
BASE_VARIANTS = {"dp": ["--algo", "dp"], "dpag": ["--algo", "dpag", "--preset", "paper"]}
ABLATIONS = {
    "gamma": {f"dpag-gamma{g:g}": ["--gamma", str(g)] for g in (0.0, 0.5, 2.0, 5.0)},
    "tau": {f"dpag-tau{t:g}": ["--tau", str(t)] for t in (0.2, 1.5)},
    "kl": {f"dpag-kl{k:g}": ["--lambda-kl", str(k)] for k in (0.0, 10.0)},
    "loss": {
        "dpag-lh": ["--lambda-cont", "0", "--lambda-lh", "1"],
        "dpag-contlh": ["--lambda-cont", "1", "--lambda-lh", "1"],
    },
    "preset": {"dpag-reference": ["--preset", "reference"]},
}
# what each ablation variant is, for the table (the dpag row is the reference point of every group)
ABLATION_LABELS = {
    "dp": "DP",
    "dpag": "DP-AG (gamma 1, tau 0.8, lambda_KL 1, contrastive, paper)",
    **{f"dpag-gamma{g:g}": f"gamma = {g:g}" for g in (0.0, 0.5, 2.0, 5.0)},
    **{f"dpag-tau{t:g}": f"tau = {t:g}" for t in (0.2, 1.5)},
    **{f"dpag-kl{k:g}": f"lambda_KL = {k:g}" for k in (0.0, 10.0)},
    "dpag-lh": "likelihood instead of contrastive (lambda_cont 0, lambda_LH 1)",
    "dpag-contlh": "contrastive + likelihood (lambda_cont 1, lambda_LH 1)",
    "dpag-reference": "reference preset (released code)",
}

FULL = dict(
    tasks=",".join(TASKS),
    seeds=3,
    episodes=50,
    demos=100,
    epochs=100,
    batch_size=256,
    ablations="all",
    val_every=1,
    val_batches=2,
)
QUICK = dict(
    tasks=",".join(TASKS),
    seeds=1,
    episodes=5,
    demos=20,
    epochs=6,
    batch_size=64,
    ablations="none",
    val_every=1,
    val_batches=1,
)
# settings that change what a run learns: an OUT holds runs of one setting only
PLAN_KEYS = (
    "demos",
    "epochs",
    "batch_size",
    "lr",
    "warmup_steps",
    "num_inference_steps",
    "val_every",
    "val_batches",
    "demo_seed",
    "down_dims",
)


# ---------------------------------------------------------------------------------------------- orchestration
def child_env() -> dict:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "PYTHONUNBUFFERED": "1",
    }
    env.setdefault("MUJOCO_GL", "egl")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_logged(cmd: list[str], log: Path, env: dict | None = None) -> None:
    """Run a child to completion, stdout+stderr appended to log; raise naming the command and the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        f.write(("$ " + shlex.join(cmd) + "\n").encode())
        f.flush()
        rc = subprocess.call(cmd, cwd=REPO, env=env or child_env(), stdout=f, stderr=subprocess.STDOUT)
    if rc != 0:
        tail = log.read_text(errors="replace")[-2000:]
        raise RuntimeError(f"{shlex.join(cmd)} exited with {rc} (log {log}):\n{tail}")


@dataclass
class Unit:
    task: str
    variant: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.task}_{self.variant}_s{self.seed}"


class Workspace:
    """OUT's layout and the subprocess steps; every step skips itself when its product is already there."""

    def __init__(self, args):
        self.a = args
        self.out = Path(args.out)
        self.py = sys.executable

    def data(self, task: str) -> Path:
        return self.out / "data" / f"{task}.zarr"

    def run_dir(self, u: Unit) -> Path:
        return self.out / "runs" / u.task / u.variant / f"s{u.seed}"

    def bundle(self, u: Unit) -> Path:
        return self.out / "models" / u.name / "1"

    def eval_json(self, u: Unit) -> Path:
        return self.out / "evals" / f"{u.name}.json"

    def log(self, name: str) -> Path:
        return self.out / "logs" / f"{name}.log"

    # --- steps
    def collect(self, task: str) -> bool:
        done = self.data(task).with_suffix(".done.json")
        want = {"task": task, "episodes": self.a.demos, "seed": self.a.demo_seed}
        if done.exists() and json.loads(done.read_text()) == want:
            return False
        run_logged(
            [
                self.py,
                "-m",
                "sim_robot.collect",
                "--task",
                task,
                "--episodes",
                str(self.a.demos),
                "--out",
                str(self.data(task)),
                "--seed",
                str(self.a.demo_seed),
            ],
            self.log(f"collect_{task}"),
        )
        done.write_text(json.dumps(want))
        return True

    def train_cmd(self, u: Unit) -> list[str]:
        a = self.a
        variant_flags = BASE_VARIANTS.get(u.variant) or BASE_VARIANTS["dpag"] + ABLATION_FLAGS[u.variant]
        cmd = [
            self.py,
            "-m",
            "training.train",
            "--data",
            str(self.data(u.task)),
            "--out",
            str(self.run_dir(u)),
            *variant_flags,
            "--seed",
            str(u.seed),
            "--epochs",
            str(a.epochs),
            "--batch-size",
            str(a.batch_size),
            "--lr",
            str(a.lr),
            "--warmup-steps",
            str(a.warmup_steps),
            "--num-inference-steps",
            str(a.num_inference_steps),
            "--val-steps",
            str(a.num_inference_steps),
            "--val-every",
            str(a.val_every),
            "--val-batches",
            str(a.val_batches),
            "--checkpoint-every",
            str(max(1, min(10, a.epochs))),
            "--task",
            u.task,
        ]
        if a.down_dims:
            cmd += ["--down-dims", *map(str, a.down_dims)]
        return cmd

    def train(self, u: Unit) -> bool:
        rd = self.run_dir(u)
        latest = rd / "checkpoints" / "latest.pt"
        metrics = rd / "metrics.csv"
        if latest.exists() and metrics.exists():
            with open(metrics) as f:
                done_epochs = sum(1 for _ in csv.DictReader(f))
            if done_epochs >= self.a.epochs:
                return False
            drop_rows_after_checkpoint(metrics, latest)
            cmd = self.train_cmd(u) + ["--resume"]
        else:
            cmd = self.train_cmd(u)
        run_logged(cmd, self.log(f"train_{u.name}"))
        if not self.a.keep_checkpoints:  # latest.pt is what export needs; epoch_NNNN.pt are 80 MB each
            for p in (rd / "checkpoints").glob("epoch_*.pt"):
                p.unlink()
        return True

    def export(self, u: Unit) -> bool:
        if (self.bundle(u) / "model.json").exists():
            return False
        run_logged(
            [
                self.py,
                "-m",
                "training.export",
                str(self.run_dir(u)),
                "--out",
                str(self.bundle(u)),
                "--default-steps",
                str(self.a.num_inference_steps),
            ],
            self.log(f"export_{u.name}"),
        )
        return True

    def evaluate(self, u: Unit) -> bool:
        ej = self.eval_json(u)
        if ej.exists() and len(json.loads(ej.read_text())["episodes"]) == self.a.episodes:
            return False
        ej.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="dpag-eval-") as tmp:
            serve = Path(tmp) / "models"
            serve.mkdir()
            (serve / u.name).symlink_to(self.bundle(u).parent.resolve(), target_is_directory=True)
            log = self.log(f"server_{u.name}")
            with LocalServer(serve, log.parent, zenoh=False, env=child_env(), log_path=log) as server:
                cmd = [
                    self.py,
                    "-m",
                    "sim_robot.run",
                    "--server",
                    server.url,
                    "--model",
                    u.name,
                    "--task",
                    u.task,
                    "--episodes",
                    str(self.a.episodes),
                    "--seed",
                    str(self.a.eval_seed),
                    "--pace",
                    "sync",
                    "--num-inference-steps",
                    str(self.a.num_inference_steps),
                    "--json",
                    str(ej) + ".part",
                ]
                if self.a.time_limit is not None:
                    cmd += ["--time-limit", str(self.a.time_limit)]
                run_logged(cmd, self.log(f"eval_{u.name}"))
        os.replace(str(ej) + ".part", ej)
        return True


def drop_rows_after_checkpoint(metrics_csv: Path, latest: Path) -> None:
    """Before a resume: forget the metrics.csv rows of epochs after the checkpoint (training appends them again)."""
    import torch

    last = int(torch.load(latest, map_location="cpu", weights_only=True)["epoch"])
    with open(metrics_csv) as f:
        lines = f.readlines()
    keep = lines[:1] + [ln for ln in lines[1:] if ln.strip() and int(ln.split(",", 1)[0]) <= last]
    if len(keep) != len(lines):
        metrics_csv.write_text("".join(keep))


ABLATION_FLAGS = {k: v for group in ABLATIONS.values() for k, v in group.items()}


def ablation_variants(spec: str) -> list[str]:
    if spec in ("", "none"):
        return []
    groups = list(ABLATIONS) if spec == "all" else [g.strip() for g in spec.split(",") if g.strip()]
    unknown = [g for g in groups if g not in ABLATIONS]
    if unknown:
        raise SystemExit(f"--ablations: unknown group(s) {unknown}; choose from {list(ABLATIONS)}, 'all' or 'none'")
    return [v for g in groups for v in ABLATIONS[g]]


def plan_units(tasks: list[str], seeds: int, ablation_task: str | None, ablations: list[str]) -> list[Unit]:
    """DP and DP-AG side by side, seed by seed, task by task; ablations (one task) after the main comparison."""
    units = [Unit(t, m, s) for s in range(seeds) for t in tasks for m in METHODS]
    if ablations:
        units += [Unit(ablation_task, v, s) for s in range(seeds) for v in ablations]
    return units


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m training.evaluate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, type=Path, help="workspace: data/, runs/, models/, evals/, logs/, results")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"reduced protocol (< 20 min on 2 cores): {QUICK}; explicit flags still override",
    )
    p.add_argument("--tasks", default=None, help=f"comma-separated (default: all four: {','.join(TASKS)})")
    p.add_argument("--seeds", type=int, default=None, help="training seeds 0..N-1 (full 3, quick 1)")
    p.add_argument("--episodes", type=int, default=None, help="closed-loop episodes per checkpoint (full 50, quick 5)")
    p.add_argument("--demos", type=int, default=None, help="expert demonstrations per task (full 100, quick 20)")
    p.add_argument("--epochs", type=int, default=None, help="training epochs, both methods (full 100, quick 6)")
    p.add_argument("--batch-size", type=int, default=None, help="full 256, quick 64")
    p.add_argument(
        "--lr", type=float, default=1e-3, help="AdamW lr, both methods (DP's 1e-4 underfits in a CPU budget)"
    )
    p.add_argument("--warmup-steps", type=int, default=100)
    p.add_argument("--num-inference-steps", type=int, default=16, help="DDIM steps for validation and serving")
    p.add_argument("--val-every", type=int, default=None)
    p.add_argument("--val-batches", type=int, default=None)
    p.add_argument(
        "--down-dims", type=int, nargs="+", default=None, help="U-Net widths (default the small (64,128,256))"
    )
    p.add_argument(
        "--ablations", default=None, help=f"'all', 'none' or groups from {list(ABLATIONS)} (full: all, quick: none)"
    )
    p.add_argument("--ablation-task", default="candy_push")
    p.add_argument(
        "--mse-threshold",
        type=float,
        default=None,
        help="fixed validation MSE threshold (default: --threshold-factor x DP's final val MSE, per task)",
    )
    p.add_argument("--threshold-factor", type=float, default=2.0)
    p.add_argument(
        "--time-limit", type=float, default=None, help="episode time limit (s) for evaluation; default task's"
    )
    p.add_argument("--demo-seed", type=int, default=0, help="first demonstration seed")
    p.add_argument(
        "--eval-seed", type=int, default=100_000, help="first evaluation episode seed (same for every model)"
    )
    p.add_argument("--jobs", type=int, default=2, help="children run at once (each single-threaded)")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep checkpoints/epoch_NNNN.pt (80 MB each)")
    a = p.parse_args(argv)
    preset = QUICK if a.quick else FULL
    for k, v in preset.items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    a.task_list = [t.strip() for t in a.tasks.split(",") if t.strip()]
    bad = [t for t in a.task_list if t not in TASKS]
    if bad or not a.task_list:
        p.error(f"--tasks: unknown {bad or 'empty'}; choose from {','.join(TASKS)}")
    if a.ablation_task not in TASKS:
        p.error(f"--ablation-task {a.ablation_task!r} is not one of {','.join(TASKS)}")
    for k in ("seeds", "episodes", "demos", "epochs", "batch_size", "jobs", "val_every", "val_batches"):
        if getattr(a, k) < 1:
            p.error(f"--{k.replace('_', '-')} must be >= 1, got {getattr(a, k)}")
    if a.demos < 2:
        p.error("--demos must be >= 2 (one episode is held out for validation)")
    return a


def check_plan(a: argparse.Namespace, out: Path) -> None:
    plan = {k: getattr(a, k) for k in PLAN_KEYS}
    path = out / "plan.json"
    if path.exists():
        old = json.loads(path.read_text())
        diff = {k: (old.get(k), plan[k]) for k in PLAN_KEYS if old.get(k) != plan[k]}
        if diff:
            raise SystemExit(
                f"{out} holds runs made with other settings {{setting: (there, now)}} = {diff}; "
                "use another --out or the same settings"
            )
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plan, indent=2))


def execute(ws: Workspace, units: list[Unit], tasks: list[str], jobs: int) -> tuple[list[str], int, int]:
    """Run the plan with `jobs` children at once; returns (failures, steps run, steps planned). A failure stops
    only its own chain."""
    total = len(tasks) + 3 * len(units)
    bar = tqdm(total=total, desc="evaluate", unit="step", dynamic_ncols=True)
    lock = threading.Lock()
    failures: list[str] = []
    ran = []

    def step(label: str, fn: Callable[..., bool], *x: str | Unit) -> None:
        t0 = time.time()
        did = fn(*x)
        with lock:
            bar.update(1)
            bar.set_postfix_str(label)
            if did:
                ran.append(label)
                tqdm.write(f"[{time.strftime('%H:%M:%S')}] {label} done in {time.time() - t0:.0f} s")

    def chain(u: Unit, collected: cf.Future) -> None:
        collected.result()
        for name, fn in (("train", ws.train), ("export", ws.export), ("eval", ws.evaluate)):
            step(f"{name} {u.name}", fn, u)

    with cf.ThreadPoolExecutor(max_workers=jobs) as pool:  # FIFO: every collect starts before any chain
        coll = {t: pool.submit(step, f"collect {t}", ws.collect, t) for t in tasks}
        futs = {pool.submit(chain, u, coll[u.task]): u for u in units}
        for f in cf.as_completed(list(futs)):
            if f.exception() is not None:
                u = futs[f]
                msg = f"{u.name}: {f.exception()}"
                failures.append(msg)
                tqdm.write("FAILED " + msg)
    bar.close()
    return failures, len(ran), total


def record_wall(out: Path, wall_s: float, ran: int) -> tuple[float, int]:
    """Accumulate the wall time of the calls that ran something in OUT/timing.json: (total s, such calls)."""
    path = out / "timing.json"
    t = json.loads(path.read_text()) if path.exists() else {"wall_s": 0.0, "calls": 0}
    if ran:
        t = {"wall_s": t["wall_s"] + wall_s, "calls": t["calls"] + 1}
        path.write_text(json.dumps(t))
    return t["wall_s"], t["calls"]


def report(ws: Workspace, units: list[Unit], a: argparse.Namespace, wall_txt: str) -> str:
    results = []
    for u in units:
        ej, mc = ws.eval_json(u), ws.run_dir(u) / "metrics.csv"
        if ej.exists() and mc.exists():
            results.append(load_run(u.task, u.variant, u.seed, ej, mc))
    if not results:
        return "no finished evaluation to report"
    thr = thresholds(results, a.threshold_factor, a.mse_threshold)
    rows = aggregate(results, thr)
    main_rows = [r for r in rows if r["variant"] in METHODS and r["task"] in a.task_list]
    abl = [r for r in rows if r["task"] == a.ablation_task]
    if not any(r["variant"] not in METHODS for r in abl):  # no ablation variant finished: no ablation table
        abl = []
    write_csv(rows, ws.out / "results.csv")
    write_runs_csv(results, thr, ws.out / "runs.csv")
    plot_success_jerk(main_rows, ws.out / "success_jerk.png")
    plot_val_mse(results, thr, ws.out / "val_mse.png", tasks=a.task_list)
    plot_trajectories(results, ws.out / "trajectories.png")
    pngs = ["success_jerk.png", "val_mse.png", "trajectories.png"]
    if abl:
        plot_ablation(abl, ws.out / "ablation.png")
        plot_val_mse(
            results,
            thr,
            ws.out / "ablation_val_mse.png",
            tuple(r["variant"] for r in abl),
            f"ablations on {a.ablation_task}: validation action MSE vs epoch",
            [a.ablation_task],
        )
        pngs += ["ablation.png", "ablation_val_mse.png"]
    thr_txt = (
        f"fixed {a.mse_threshold:g}"
        if a.mse_threshold is not None
        else f"{a.threshold_factor:g} x DP's final validation action MSE (mean over seeds) per task"
    )
    cmd = (
        "python -m training.evaluate " + shlex.join(sys.argv[1:])
        if a.argv is None
        else "python -m training.evaluate " + shlex.join(a.argv)
    )
    text = [
        "# DP vs DP-AG on the simulated UR5",
        "",
        f"Command: `{cmd}`  ",
        f"Wall time: {wall_txt}.  ",
        f"Protocol: {a.demos} expert demos per task, {a.seeds} training seed(s), {a.epochs} epochs, batch "
        f"{a.batch_size}, AdamW lr {a.lr:g} with {a.warmup_steps} warm-up steps and cosine decay, EMA, "
        f"U-Net down_dims {tuple(a.down_dims) if a.down_dims else '(64, 128, 256)'}, low-dim observations; "
        f"identical for DP and DP-AG. Validation: DDIM-{a.num_inference_steps} sampled-chunk action MSE "
        f"(normalised) on held-out episodes every {a.val_every} epoch(s). Closed loop: {a.episodes} episodes per "
        f"checkpoint (seeds {a.eval_seed}..{a.eval_seed + a.episodes - 1}, the same for every checkpoint), "
        f"`sim_robot.run --pace sync` through the served ONNX bundle, DDIM-{a.num_inference_steps}.  ",
        f"Threshold for 'epochs to val MSE': {thr_txt}. Cells: mean ± sample std over training seeds "
        "(± 0 with one seed); time to complete averages successful episodes only; jerk in m/s³.",
        "",
        "## DP vs DP-AG",
        "",
        markdown_table(main_rows),
        "",
        *[f"- {v}" for v in verdicts(main_rows)],
        "",
    ]
    if abl:
        text += [
            f"## Ablations on {a.ablation_task} (DP-AG, one setting changed)",
            "",
            markdown_table(abl, ("task", "variant"), lambda v: ABLATION_LABELS.get(v, v)),
            "",
        ]
    text += ["Plots: " + ", ".join(pngs), ""]
    md = "\n".join(text)
    (ws.out / "results.md").write_text(md)
    return md


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    a.argv = argv
    out = a.out
    check_plan(a, out)
    abl = ablation_variants(a.ablations)
    tasks = list(a.task_list)
    if abl and a.ablation_task not in tasks:
        tasks.append(a.ablation_task)
    units = plan_units(a.task_list, a.seeds, a.ablation_task, abl)
    if abl and a.ablation_task not in a.task_list:  # the ablations' reference points
        units = [Unit(a.ablation_task, m, s) for s in range(a.seeds) for m in METHODS] + units
    ws = Workspace(a)
    print(
        f"plan: {len(tasks)} task(s) x {a.demos} demos; {len(units)} trainings ({a.epochs} epochs each), "
        f"exports and {a.episodes}-episode evaluations; {a.jobs} at once; logs in {out / 'logs'}",
        flush=True,
    )
    t0 = time.time()
    failures, ran, total = execute(ws, units, tasks, a.jobs)
    wall, calls = record_wall(out, time.time() - t0, ran)
    md = report(
        ws,
        units,
        a,
        f"{wall / 60:.1f} min with {a.jobs} jobs over {calls} call(s) that ran steps "
        f"(this call: {(time.time() - t0) / 60:.1f} min, {total - ran} of {total} steps reused)",
    )
    print("\n" + md)
    print(f"wrote {out / 'results.md'}, {out / 'results.csv'}, {out / 'runs.csv'} and the PNGs in {out}")
    if failures:
        print(f"{len(failures)} chain(s) failed:\n" + "\n".join(failures), file=sys.stderr)
        return 1
    return 0
