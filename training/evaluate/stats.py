"""The statistics, in one place: success-rate intervals (Wilson), paired differences (t over training seeds,
bootstrap over episodes), mean +- std, epochs to a threshold; and the evaluation's results table, CSVs and verdicts."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

METHODS = ("dp", "dpag")


# ---------------------------------------------------------------------------------------------- aggregation
def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate, in percent."""
    if n == 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return 100.0 * max(0.0, centre - half), 100.0 * min(1.0, centre + half)


# two-sided 95% quantiles of Student's t for 1..10 degrees of freedom (then the normal's 1.96 is within 6%)
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def paired_t_interval(diffs: list[float]) -> tuple[float, float, float]:
    """Mean of paired differences and its 95% t interval (NaN bounds for a single pair)."""
    d = np.asarray(diffs, float)
    if len(d) < 2:
        return float(d.mean()), float("nan"), float("nan")
    half = (T975[len(d) - 2] if len(d) - 1 <= len(T975) else 1.96) * d.std(ddof=1) / np.sqrt(len(d))
    return float(d.mean()), float(d.mean() - half), float(d.mean() + half)


BOOTSTRAP_RESAMPLES = 100_000  # resampled intervals move by well under a point at this count (fixed generator)


def exact_paired_bootstrap(xa: np.ndarray, xb: np.ndarray) -> tuple[float, float]:
    """95% percentile interval of mean(xb - xa) in points for 0/1 outcomes, computed exactly: each pair's difference
    is -1, 0 or +1, so a resample's sum is N+ - N- with (N+, N-, N0) multinomial over the observed frequencies, and
    the bootstrap distribution is summed in closed form instead of drawn (no resampling noise)."""
    d = np.asarray(xb, float) - np.asarray(xa, float)
    n = len(d)
    p_up, p_down = float((d > 0).mean()), float((d < 0).mean())
    p_zero = 1.0 - p_up - p_down
    pmf = np.zeros(2 * n + 1)  # index k + n holds P(N+ - N- = k)
    log_fact = np.array([math.lgamma(i + 1) for i in range(n + 1)])

    def log_p(count: int, p: float) -> float:
        return count * math.log(p) if p > 0 else (0.0 if count == 0 else -math.inf)

    for up in range(n + 1):
        for down in range(n - up + 1):
            lp = log_fact[n] - log_fact[up] - log_fact[down] - log_fact[n - up - down]
            lp += log_p(up, p_up) + log_p(down, p_down) + log_p(n - up - down, p_zero)
            if lp > -math.inf:
                pmf[up - down + n] += math.exp(lp)
    cdf = np.cumsum(pmf) / pmf.sum()
    values = 100.0 * (np.arange(2 * n + 1) - n) / n
    lo = values[int(np.searchsorted(cdf, 0.025 - 1e-12))]
    hi = values[int(np.searchsorted(cdf, 0.975 - 1e-12))]
    return float(lo), float(hi)


def bootstrap_difference(
    xa: np.ndarray, xb: np.ndarray, n: int = BOOTSTRAP_RESAMPLES, seed: int = 0
) -> tuple[float, float]:
    """95% percentile interval of mean(xb - xa) in points (x 100), resampling the pairs: exact for 0/1 outcomes
    (:func:`exact_paired_bootstrap`), else ``n`` resamples from a fixed generator."""
    xa, xb = np.asarray(xa, float), np.asarray(xb, float)
    if np.isin(xa, (0.0, 1.0)).all() and np.isin(xb, (0.0, 1.0)).all():
        return exact_paired_bootstrap(xa, xb)
    d = xb - xa
    rng = np.random.default_rng(seed)
    chunks = [10_000] * (n // 10_000) + ([n % 10_000] if n % 10_000 else [])  # bounded memory a draw
    means = np.concatenate([d[rng.integers(0, len(d), (m, len(d)))].mean(axis=1) for m in chunks])
    return float(np.percentile(100.0 * means, 2.5)), float(np.percentile(100.0 * means, 97.5))


def bootstrap_over_seeds_and_episodes(
    pairs: list[tuple[np.ndarray, np.ndarray]], n: int = BOOTSTRAP_RESAMPLES, seed: int = 0
) -> tuple[float, float]:
    """95% percentile interval of the mean over training seeds of mean(xb - xa), in points: each resample draws the
    training seeds with replacement, then the episode pairs within each drawn seed with replacement."""
    rng = np.random.default_rng(seed)
    diffs = [np.asarray(xb, float) - np.asarray(xa, float) for xa, xb in pairs]
    total = np.zeros(n)
    for _ in diffs:  # one drawn seed a position; its episodes resampled independently of every other position
        drawn = rng.integers(0, len(diffs), n)
        for k, d in enumerate(diffs):
            rows = np.flatnonzero(drawn == k)
            total[rows] += d[rng.integers(0, len(d), (len(rows), len(d)))].mean(axis=1)
    means = 100.0 * total / len(diffs)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def mean_std(values: Iterable[float | None]) -> tuple[float, float, int]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value) over the finite values, and their count."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def fmt_ms(values: Iterable[float | None], digits: int = 1) -> str:
    m, s, n = mean_std(values)
    if n == 0:
        return "-"
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def epochs_to_threshold(val_curve: list[tuple[int, float]], threshold: float) -> int | None:
    """First epoch (1-based: epochs of training done) whose validation MSE is <= threshold; None if never."""
    for epoch, mse in sorted(val_curve):
        if np.isfinite(mse) and mse <= threshold:
            return int(epoch)
    return None


def fmt_epochs(reached: list[int | None]) -> str:
    """'m ± s' over the seeds that reached the threshold; '(k/n seeds)' when not all did; 'not reached' if none."""
    hit = [e for e in reached if e is not None]
    if not hit:
        return "not reached"
    txt = fmt_ms(hit, 1)
    return txt if len(hit) == len(reached) else f"{txt} ({len(hit)}/{len(reached)} seeds)"


def read_val_curve(metrics_csv: Path) -> list[tuple[int, float]]:
    """(epochs done, val_action_mse) for every validated epoch of a training run's metrics.csv."""
    out = []
    with open(metrics_csv) as f:
        for r in csv.DictReader(f):
            v = r.get("val_action_mse", "")
            if v not in ("", "nan", None):
                out.append((int(r["epoch"]) + 1, float(v)))
    return out


@dataclass
class RunResult:
    """One (task, variant, training seed): its closed-loop evaluation and its validation curve."""

    task: str
    variant: str
    seed: int
    success: float  # % of episodes
    avg_jerk: float
    iou: float
    time_to_complete: float  # mean over successful episodes (NaN when none)
    val_curve: list[tuple[int, float]] = field(default_factory=list)
    paths: list[tuple[list, bool]] = field(default_factory=list)  # (ee xy path, success) per episode

    @property
    def final_val(self) -> float:
        return self.val_curve[-1][1] if self.val_curve else float("nan")


def load_run(task: str, variant: str, seed: int, eval_json: Path, metrics_csv: Path) -> RunResult:
    doc = json.loads(eval_json.read_text())
    eps = doc["episodes"]

    def f(k: str) -> list[float]:
        return [float(e[k]) if e.get(k) is not None else float("nan") for e in eps]

    return RunResult(
        task,
        variant,
        seed,
        success=100.0 * float(np.mean([bool(e["success"]) for e in eps])),
        avg_jerk=mean_std(f("avg_jerk"))[0],
        iou=mean_std(f("iou"))[0],
        time_to_complete=mean_std(f("time_to_complete"))[0],
        val_curve=read_val_curve(metrics_csv),
        paths=[(e.get("ee_xy") or [], bool(e["success"])) for e in eps],
    )


def thresholds(results: list[RunResult], factor: float, fixed: float | None) -> dict[str, float]:
    """Per task: the fixed value, or factor x the mean over seeds of DP's final validation MSE."""
    out = {}
    for task in dict.fromkeys(r.task for r in results):
        if fixed is not None:
            out[task] = fixed
        else:
            m = mean_std([r.final_val for r in results if r.task == task and r.variant == "dp"])[0]
            out[task] = factor * m
    return out


def aggregate(results: list[RunResult], thr: dict[str, float]) -> list[dict]:
    """One row per (task, variant), in first-seen order: mean/std/n of every metric over training seeds."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.task, r.variant), []).append(r)
    rows = []
    for (task, variant), rs in groups.items():
        rs = sorted(rs, key=lambda r: r.seed)
        t = thr.get(task, float("nan"))
        reached = [epochs_to_threshold(r.val_curve, t) if np.isfinite(t) else None for r in rs]
        row = {"task": task, "variant": variant, "seeds": len(rs), "threshold": t, "epochs_to_threshold": reached}
        for key in ("success", "avg_jerk", "iou", "time_to_complete", "final_val"):
            m, s, n = mean_std([getattr(r, key) for r in rs])
            row[key] = (m, s, n)
        rows.append(row)
    return rows


def _cell(row: dict, key: str, digits: int) -> str:
    m, s, n = row[key]
    return "-" if n == 0 else f"{m:.{digits}f} ± {s:.{digits}f}"


TABLE_COLS = [
    ("success", "success %", 1),
    ("avg_jerk", "avg jerk (m/s³)", 1),
    ("iou", "IoU %", 1),
    ("time_to_complete", "time to complete (s)", 2),
    ("final_val", "final val action MSE", 4),
]


def markdown_table(
    rows: list[dict], first: tuple[str, str] = ("task", "method"), label: Callable[[str], str] | None = None
) -> str:
    head = (
        [first[0], first[1], "seeds"] + [h for _, h, _ in TABLE_COLS] + ["epochs to val MSE <= threshold", "threshold"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        name = label(r["variant"]) if label else {"dp": "DP", "dpag": "DP-AG"}.get(r["variant"], r["variant"])
        cells = [r["task"], name, str(r["seeds"])] + [_cell(r, k, d) for k, _, d in TABLE_COLS]
        cells += [fmt_epochs(r["epochs_to_threshold"]), f"{r['threshold']:.4f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_csv(rows: list[dict], path: Path) -> None:
    fields = ["task", "variant", "seeds"]
    for k, _, _ in TABLE_COLS:
        fields += [f"{k}_mean", f"{k}_std", f"{k}_n"]
    fields += [
        "threshold",
        "epochs_to_threshold_mean",
        "epochs_to_threshold_std",
        "seeds_reaching_threshold",
        "epochs_to_threshold_per_seed",
    ]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        for r in rows:
            d = {"task": r["task"], "variant": r["variant"], "seeds": r["seeds"], "threshold": r["threshold"]}
            for k, _, _ in TABLE_COLS:
                d[f"{k}_mean"], d[f"{k}_std"], d[f"{k}_n"] = r[k]
            m, s, n = mean_std([e for e in r["epochs_to_threshold"] if e is not None])
            d.update(
                epochs_to_threshold_mean=m,
                epochs_to_threshold_std=s,
                seeds_reaching_threshold=n,
                epochs_to_threshold_per_seed=" ".join("-" if e is None else str(e) for e in r["epochs_to_threshold"]),
            )
            w.writerow(d)


def write_runs_csv(results: list[RunResult], thr: dict[str, float], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "task",
                "variant",
                "seed",
                "success_%",
                "avg_jerk",
                "iou",
                "time_to_complete",
                "final_val_action_mse",
                "epochs_to_threshold",
            ]
        )
        for r in results:
            e = epochs_to_threshold(r.val_curve, thr[r.task]) if np.isfinite(thr.get(r.task, np.nan)) else None
            w.writerow(
                [
                    r.task,
                    r.variant,
                    r.seed,
                    r.success,
                    r.avg_jerk,
                    r.iou,
                    r.time_to_complete,
                    r.final_val,
                    "" if e is None else e,
                ]
            )


def verdicts(rows: list[dict]) -> list[str]:
    """Plain statements per task: does DP-AG beat DP on success (and on epochs to the threshold)?"""
    by = {(r["task"], r["variant"]): r for r in rows}
    out = []
    for task in dict.fromkeys(r["task"] for r in rows):
        dp, ag = by.get((task, "dp")), by.get((task, "dpag"))
        if dp is None or ag is None:
            continue
        (sd, ssd, _), (sa, ssa, _) = dp["success"], ag["success"]
        if sa > sd + max(ssd, ssa):
            word = "DP-AG beats DP on success"
        elif sa > sd:
            word = "DP-AG is ahead of DP on success by less than one std (not a clear win)"
        elif sa == sd:
            word = "DP-AG does not beat DP on success (equal)"
        else:
            word = "DP-AG does not beat DP on success"
        e_dp = [e for e in dp["epochs_to_threshold"] if e is not None]
        e_ag = [e for e in ag["epochs_to_threshold"] if e is not None]
        conv = (
            f"epochs to val MSE <= {dp['threshold']:.4f}: DP {fmt_epochs(dp['epochs_to_threshold'])}, "
            f"DP-AG {fmt_epochs(ag['epochs_to_threshold'])}"
        )
        if e_dp and e_ag:
            conv += f" (DP-AG/DP = {np.mean(e_ag) / np.mean(e_dp):.2f})"
        out.append(
            f"{task}: {word} ({sa:.1f} ± {ssa:.1f} % vs {sd:.1f} ± {ssd:.1f} %); "
            f"final val MSE DP-AG {ag['final_val'][0]:.4f} vs DP {dp['final_val'][0]:.4f}; {conv}."
        )
    return out
