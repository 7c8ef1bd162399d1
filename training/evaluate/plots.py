"""The evaluation's PNGs: success and jerk, validation MSE against epoch, trajectories, ablations."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from training.evaluate.stats import METHODS, RunResult
from training.outputs import pyplot

# ---------------------------------------------------------------------------------------------- plots
COLORS = {"dp": "tab:blue", "dpag": "tab:orange"}


def plot_success_jerk(rows: list[dict], path: Path) -> None:
    plt = pyplot()
    tasks = list(dict.fromkeys(r["task"] for r in rows if r["variant"] in METHODS))
    by = {(r["task"], r["variant"]): r for r in rows}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(tasks))
    for ax, key, ylabel in ((axes[0], "success", "success rate (%)"), (axes[1], "avg_jerk", "average jerk (m/s³)")):
        for i, method in enumerate(METHODS):
            vals = [by[(t, method)][key] if (t, method) in by else (np.nan, np.nan, 0) for t in tasks]
            ax.bar(
                x + (i - 0.5) * 0.38,
                [v[0] for v in vals],
                0.38,
                yerr=[v[1] for v in vals],
                capsize=3,
                label={"dp": "DP", "dpag": "DP-AG"}[method],
                color=COLORS[method],
            )
        ax.set_xticks(x, tasks, rotation=15), ax.set_ylabel(ylabel), ax.grid(alpha=0.3, axis="y")
    axes[0].set_ylim(0, 100)
    axes[0].legend()
    fig.suptitle("DP vs DP-AG, closed loop through the served bundle (mean ± std over training seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_val_mse(
    results: list[RunResult],
    thr: dict[str, float],
    path: Path,
    variants: tuple[str, ...] = METHODS,
    title: str = "validation action MSE vs epoch",
    tasks: list[str] | None = None,
) -> None:
    plt = pyplot()
    tasks = tasks or list(dict.fromkeys(r.task for r in results if r.variant in variants))
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(max(6.0, 4.2 * len(tasks)), 3.6), squeeze=False)
    cmap = plt.get_cmap("tab20")
    for ax, task in zip(axes[0], tasks):
        for i, v in enumerate(variants):
            curves = [dict(r.val_curve) for r in results if r.task == task and r.variant == v and r.val_curve]
            if not curves:
                continue
            epochs = sorted(set.intersection(*(set(c) for c in curves)))
            arr = np.array([[c[e] for e in epochs] for c in curves])
            m, s = arr.mean(0), arr.std(0, ddof=1) if len(arr) > 1 else np.zeros(len(epochs))
            color = COLORS.get(v, cmap(i % 20))
            ax.plot(epochs, m, label={"dp": "DP", "dpag": "DP-AG"}.get(v, v), color=color, marker="o", ms=2.5)
            ax.fill_between(epochs, np.maximum(m - s, 1e-6), m + s, color=color, alpha=0.2)
        if np.isfinite(thr.get(task, np.nan)):
            ax.axhline(thr[task], color="gray", ls="--", lw=1, label=f"threshold {thr[task]:.3g}")
        ax.set_yscale("log"), ax.set_xlabel("epoch"), ax.set_title(task), ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("val action MSE (normalised)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(results: list[RunResult], path: Path, n_episodes: int = 3) -> None:
    plt = pyplot()
    tasks = list(dict.fromkeys(r.task for r in results if r.variant in METHODS))
    fig, axes = plt.subplots(max(1, len(tasks)), 2, figsize=(8, 3.6 * max(1, len(tasks))), squeeze=False)
    for row, task in zip(axes, tasks):
        for ax, method in zip(row, METHODS):
            rs = sorted((r for r in results if r.task == task and r.variant == method), key=lambda r: r.seed)
            if not rs:
                ax.set_axis_off()
                continue
            for k, (xy, ok) in enumerate(rs[0].paths[:n_episodes]):
                if len(xy) and len(xy[0]):
                    a = np.asarray(xy)
                    (line,) = ax.plot(
                        a[:, 0],
                        a[:, 1],
                        ls="-" if ok else "--",
                        lw=1.2,
                        label=f"episode {k} ({'success' if ok else 'fail'})",
                    )
                    ax.plot(a[0, 0], a[0, 1], "o", color=line.get_color(), ms=4)
            ax.set_title(f"{task}: {'DP' if method == 'dp' else 'DP-AG'} (seed {rs[0].seed})", fontsize=9)
            ax.set_aspect("equal", "datalim"), ax.grid(alpha=0.3), ax.legend(fontsize=6)
            ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)")
    fig.suptitle("end-effector xy at 10 Hz, same episode seeds for both methods (o = start)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_ablation(rows: list[dict], path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    names = [r["variant"] for r in rows]
    x = np.arange(len(rows))
    for ax, key, ylabel in ((axes[0], "success", "success rate (%)"), (axes[1], "final_val", "final val MSE")):
        ax.bar(
            x,
            [r[key][0] for r in rows],
            yerr=[r[key][1] for r in rows],
            capsize=3,
            color=[COLORS.get(n, "tab:gray") for n in names],
        )
        ax.set_xticks(x, names, rotation=40, ha="right", fontsize=8), ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"DP-AG ablations on {rows[0]['task']}" if rows else "ablations")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
