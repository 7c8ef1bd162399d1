"""Task metrics shared by the expert, DP and DP-AG evaluations (the paper's Table 4 columns).

- average jerk: the paper's definition (appendix, "Smoothness (Average Jerk)"): end-effector positions
  sampled at 100 Hz, j_i = (x_{i+3} - 3 x_{i+2} + 3 x_{i+1} - x_i) / dt^3, average of ||j_i|| over the
  n - 3 jerk samples a trajectory of n positions has. Units: m/s^3.
- IoU (painting): |painted AND target| / |painted OR target| of two boolean masks.
- success and time to complete (simulated seconds until the success condition first held).
"""

from __future__ import annotations

import math

import numpy as np


def average_jerk(positions: np.ndarray, dt: float) -> float:
    """Mean norm of the third finite difference of `positions` (T, D) divided by dt**3."""
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"positions must be (T, D), got shape {x.shape}")
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if len(x) < 4:
        return float("nan")
    j = (x[3:] - 3.0 * x[2:-1] + 3.0 * x[1:-2] - x[:-3]) / dt**3
    return float(np.linalg.norm(j, axis=1).mean())


def iou(mask_a: np.ndarray, mask_b: np.ndarray) -> float:
    a, b = np.asarray(mask_a, dtype=bool), np.asarray(mask_b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"masks differ in shape: {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def episode_metrics(
    ee_positions: np.ndarray,
    record_dt: float,
    success: bool,
    success_time: float | None,
    sim_time: float,
    **extra: float,
) -> dict:
    """The metrics dict every env puts in `info["metrics"]` when an episode ends."""
    out = {
        "success": bool(success),
        "avg_jerk": average_jerk(ee_positions, record_dt),
        "time_to_complete": float(success_time) if success and success_time is not None else float("nan"),
        "episode_time": float(sim_time),
    }
    out.update({k: float(v) for k, v in extra.items()})
    return out


def summarize(metrics: list[dict]) -> dict:
    """Mean and std over episodes of each metric (success as a rate in %, NaNs left out)."""
    if not metrics:
        raise ValueError("summarize needs at least one episode's metrics")
    keys = [k for k in metrics[0] if k != "success"]
    out = {"episodes": len(metrics)}
    s = np.array([m["success"] for m in metrics], dtype=float) * 100.0
    out["success_rate"] = (float(s.mean()), float(s.std()))
    for k in keys:
        v = np.array([m[k] for m in metrics if k in m and not math.isnan(m[k])], dtype=float)
        out[k] = (float(v.mean()), float(v.std())) if len(v) else (float("nan"), float("nan"))
    return out


def format_table(rows: dict[str, dict]) -> str:
    """A plain-text table, one row per (name -> summarize() output)."""
    cols = []
    for summary in rows.values():
        for k in summary:
            if k != "episodes" and k not in cols:
                cols.append(k)
    header = ["policy", "episodes"] + cols
    lines = [header]
    for name, summary in rows.items():
        line = [name, str(summary["episodes"])]
        for c in cols:
            if c in summary:
                mean, std = summary[c]
                fmt = "{:.1f} +- {:.1f}" if c in ("success_rate", "iou") else "{:.3f} +- {:.3f}"
                line.append(fmt.format(mean, std))
            else:
                line.append("-")
        lines.append(line)
    widths = [max(len(r[i]) for r in lines) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(r, widths)) for r in lines)
