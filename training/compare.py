"""Methods compared over training seeds, from the learning curves of their runs.

    python -m training.compare results/comparison/peg_in_hole --val-threshold 0.005 --success-threshold 50

DIR holds, per run, ``VARIANT_sSEED.csv`` (a ``training.learning_curve`` CSV: closed-loop figures per evaluated
checkpoint) and ``VARIANT_sSEED.metrics.csv`` (the run's ``metrics.csv``: validation action MSE every
``--val-every`` epochs), both written by ``python -m training.learning_curve RUN --name VARIANT_sSEED --out DIR``.
It writes, into DIR:

- ``summary.csv``: per variant and checkpoint epoch evaluated in every run of the comparison, mean and sample
  std over seeds of success, validation MSE, jerk, time to complete and the task's progress metrics;
- ``convergence.csv``: per variant and seed, the first epoch whose validation MSE is <= ``--val-threshold``
  and the first common checkpoint whose success is >= ``--success-threshold`` (the paper's convergence claim),
  and training minutes per epoch;
- ``paired.csv``: per variant against the first (``--order``'s baseline), at the last common checkpoint, the
  success difference for each training seed both ran (the pair shares data, schedule, sampler and seed), and their
  mean with a 95% paired-t interval over seeds;
- ``summary.md`` (the tables) and ``summary.png`` (success and validation MSE against epoch).
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from training.evaluate.stats import epochs_to_threshold, fmt_epochs, fmt_ms, mean_std, paired_t_interval, read_val_curve
from training.learning_curve import BASE_FIELDS, read_rows
from training.outputs import pyplot, write_csv_rows

RUN_CSV = re.compile(r"(?P<variant>.+)_s(?P<seed>\d+)\.csv")
SUMMARY_METRICS = ("success_rate_%", "val_action_mse", "avg_jerk", "time_to_complete")


@dataclass
class Run:
    variant: str
    seed: int
    checkpoints: dict[int, dict]  # epoch -> learning-curve row
    val_curve: list[tuple[int, float]]  # (epochs done, validation action MSE)

    @property
    def minutes_per_epoch(self) -> float:
        last = max(self.checkpoints)
        return self.checkpoints[last]["train_minutes"] / last


def load_runs(directory: Path) -> list[Run]:
    runs = []
    for path in sorted(directory.glob("*_s*.csv")):
        m = RUN_CSV.fullmatch(path.name)
        if not m:
            continue
        metrics = path.with_suffix(".metrics.csv")
        if not metrics.exists():
            raise SystemExit(f"{path} has no {metrics.name} beside it (the run's metrics.csv)")
        rows = {r["epoch"]: r for r in read_rows(path)}
        runs.append(Run(m["variant"], int(m["seed"]), rows, read_val_curve(metrics)))
    if not runs:
        raise SystemExit(f"{directory}: no VARIANT_sSEED.csv learning curves")
    return runs


def common_epochs(runs: list[Run]) -> list[int]:
    """Checkpoint epochs evaluated in every run, so that every mean is over the same seeds and epochs."""
    return sorted(set.intersection(*(set(r.checkpoints) for r in runs)))


def variants_in_order(runs: list[Run], order: list[str] | None) -> list[str]:
    found = list(dict.fromkeys(sorted(r.variant for r in runs)))
    if not order:
        return found
    unknown = set(order) - set(found)
    if unknown:
        raise SystemExit(f"--order names variants with no runs: {', '.join(sorted(unknown))}")
    return order + [v for v in found if v not in order]


def summary_rows(runs: list[Run], variants: list[str]) -> list[dict]:
    epochs = common_epochs(runs)
    progress = sorted({k for r in runs for row in r.checkpoints.values() for k in row} - set(BASE_FIELDS))
    out = []
    for v in variants:
        group = sorted((r for r in runs if r.variant == v), key=lambda r: r.seed)
        for e in epochs:
            row = {"variant": v, "epoch": e, "seeds": " ".join(str(r.seed) for r in group)}
            for key in (*SUMMARY_METRICS, *progress):
                row[f"{key}_mean"], row[f"{key}_std"], row[f"{key}_n"] = mean_std(
                    [r.checkpoints[e].get(key) for r in group]
                )
            out.append(row)
    return out


def convergence_rows(runs: list[Run], val_threshold: float, success_threshold: float) -> list[dict]:
    epochs = common_epochs(runs)
    out = []
    for r in sorted(runs, key=lambda r: (r.variant, r.seed)):
        hit = [e for e in epochs if r.checkpoints[e]["success_rate_%"] >= success_threshold]
        out.append(
            {
                "variant": r.variant,
                "seed": r.seed,
                "epochs_to_val_threshold": epochs_to_threshold(r.val_curve, val_threshold),
                "epochs_to_success_threshold": hit[0] if hit else None,
                "minutes_per_epoch": r.minutes_per_epoch,
            }
        )
    return out


def paired_rows(runs: list[Run], variants: list[str]) -> list[dict]:
    """Success of each variant minus the baseline's (variants[0]), per shared training seed, at the last common
    checkpoint, and the mean with its paired-t interval."""
    epoch = common_epochs(runs)[-1]
    by = {(r.variant, r.seed): r.checkpoints[epoch]["success_rate_%"] for r in runs}
    base, out = variants[0], []
    for v in variants[1:]:
        seeds = sorted(s for (w, s) in by if w == v and (base, s) in by)
        diffs = [by[(v, s)] - by[(base, s)] for s in seeds]
        if not diffs:
            continue
        mean, lo, hi = paired_t_interval(diffs)
        out.append(
            {
                "variant": v,
                "baseline": base,
                "epoch": epoch,
                "seeds": " ".join(map(str, seeds)),
                "differences": " ".join(f"{d:+.1f}" for d in diffs),
                "mean_difference": mean,
                "ci95_lo": lo,
                "ci95_hi": hi,
            }
        )
    return out


def markdown(
    summary: list[dict], conv: list[dict], paired: list[dict], variants: list[str], a: argparse.Namespace
) -> str:
    def cell(row: dict, key: str, digits: int) -> str:
        m, s, n = row[f"{key}_mean"], row[f"{key}_std"], row[f"{key}_n"]
        return "-" if n == 0 else f"{m:.{digits}f} ± {s:.{digits}f}"

    lines = [
        "| variant | epoch | seeds | success % | val action MSE | avg jerk | time to complete (s) |",
        "|---|---:|---|---|---|---|---|",
    ]
    for r in summary:
        lines.append(
            f"| {r['variant']} | {r['epoch']} | {r['seeds']} | {cell(r, 'success_rate_%', 1)} | "
            f"{cell(r, 'val_action_mse', 5)} | {cell(r, 'avg_jerk', 1)} | {cell(r, 'time_to_complete', 2)} |"
        )
    lines += [
        "",
        f"| variant | epochs to val MSE <= {a.val_threshold:g} | epochs to success >= {a.success_threshold:g}% "
        "(common checkpoints) | training min per epoch |",
        "|---|---|---|---|",
    ]
    for v in variants:
        group = [c for c in conv if c["variant"] == v]
        lines.append(
            f"| {v} | {fmt_epochs([c['epochs_to_val_threshold'] for c in group])} | "
            f"{fmt_epochs([c['epochs_to_success_threshold'] for c in group])} | "
            f"{fmt_ms([c['minutes_per_epoch'] for c in group], 2)} |"
        )
    if paired:
        lines += [
            "",
            "| variant - baseline | epoch | training seeds | success difference per seed (points) | mean [95% CI] |",
            "|---|---:|---|---|---|",
        ]
        for r in paired:
            lines.append(
                f"| {r['variant']} - {r['baseline']} | {r['epoch']} | {r['seeds']} | {r['differences']} | "
                f"{r['mean_difference']:+.1f} [{r['ci95_lo']:+.1f}, {r['ci95_hi']:+.1f}] |"
            )
    return "\n".join(lines)


def plot(runs: list[Run], variants: list[str], a: argparse.Namespace, path: Path) -> None:
    plt = pyplot()

    epochs = common_epochs(runs)
    fig, (ax_s, ax_v) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, v in enumerate(variants):
        group = [r for r in runs if r.variant == v]
        color = f"C{i}"
        s = np.array([[r.checkpoints[e]["success_rate_%"] for e in epochs] for r in group])
        ax_s.errorbar(
            epochs,
            s.mean(0),
            yerr=s.std(0, ddof=1) if len(s) > 1 else None,
            color=color,
            marker="o",
            capsize=3,
            label=f"{v} ({len(group)} training seeds)" if len(group) > 1 else f"{v} (1 training seed)",
        )
        for r in group:
            ax_s.plot(epochs, [r.checkpoints[e]["success_rate_%"] for e in epochs], color=color, alpha=0.25, lw=0.8)
        val_epochs = sorted(set.intersection(*(set(dict(r.val_curve)) for r in group)))
        m = np.array([[dict(r.val_curve)[e] for e in val_epochs] for r in group])
        sd = m.std(0, ddof=1) if len(m) > 1 else np.zeros(len(val_epochs))
        ax_v.plot(val_epochs, m.mean(0), color=color, marker="o", ms=2.5, label=v)
        ax_v.fill_between(val_epochs, np.maximum(m.mean(0) - sd, 1e-6), m.mean(0) + sd, color=color, alpha=0.2)
    ax_s.axhline(a.success_threshold, color="gray", ls="--", lw=1)
    ax_v.axhline(a.val_threshold, color="gray", ls="--", lw=1)
    ax_s.set_ylim(-2, 102), ax_s.set_ylabel("held-out success %, mean ± std")
    ax_v.set_yscale("log"), ax_v.set_ylabel("validation action MSE (normalised)")
    for ax in (ax_s, ax_v):
        ax.set_xlabel("epoch"), ax.grid(alpha=0.3), ax.legend(fontsize=7)
    fig.suptitle(a.directory.name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m training.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("directory", type=Path)
    p.add_argument("--val-threshold", type=float, required=True, help="validation action MSE to reach")
    p.add_argument("--success-threshold", type=float, default=50.0, help="success %% to reach")
    p.add_argument("--order", default="", help="comma-separated variants, in the tables' order")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    runs = load_runs(a.directory)
    variants = variants_in_order(runs, [v for v in a.order.split(",") if v])
    summary = summary_rows(runs, variants)
    conv = convergence_rows(runs, a.val_threshold, a.success_threshold)
    paired = paired_rows(runs, variants)
    write_csv_rows(summary, a.directory / "summary.csv")
    write_csv_rows(conv, a.directory / "convergence.csv")
    if paired:
        write_csv_rows(paired, a.directory / "paired.csv")
    table = markdown(summary, conv, paired, variants, a)
    (a.directory / "summary.md").write_text(table + "\n")
    plot(runs, variants, a, a.directory / "summary.png")
    print(table)
    print(
        f"wrote {a.directory}/summary.csv, convergence.csv, {'paired.csv, ' if paired else ''}summary.md, summary.png"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
