"""The metrics module every policy (expert, DP, DP-AG) is scored with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_robot.metrics import average_jerk, episode_metrics, format_table, iou, summarize


def test_jerk_is_zero_on_constant_velocity():
    t = np.arange(0, 2, 0.01)[:, None]
    x = np.hstack([0.1 + 0.05 * t, -0.2 * t, 0.3 + 0 * t])
    assert average_jerk(x, 0.01) == pytest.approx(0.0, abs=1e-6)


def test_jerk_of_a_cubic_matches_hand_computation():
    # x(t) = (2 t^3, -t^3, 0.5 t^3 + t): the third difference of a cubic is exact, j = (12, -6, 3) m/s^3
    dt = 0.01
    t = np.arange(0, 1.5, dt)[:, None]
    x = np.hstack([2 * t**3, -(t**3), 0.5 * t**3 + t])
    assert average_jerk(x, dt) == pytest.approx(math.sqrt(12**2 + 6**2 + 3**2), rel=1e-6)


def test_jerk_is_the_papers_finite_difference_formula():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3))
    dt = 0.01
    j = [(x[i + 3] - 3 * x[i + 2] + 3 * x[i + 1] - x[i]) / dt**3 for i in range(len(x) - 3)]
    assert average_jerk(x, dt) == pytest.approx(np.mean([np.linalg.norm(v) for v in j]))


def test_jerk_input_checks():
    with pytest.raises(ValueError, match="positions must be"):
        average_jerk(np.zeros(10), 0.01)
    with pytest.raises(ValueError, match="dt must be positive"):
        average_jerk(np.zeros((10, 3)), 0.0)
    assert math.isnan(average_jerk(np.zeros((3, 3)), 0.01))


def test_iou():
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:, :6] = True
    b[:, 4:] = True
    assert iou(a, b) == pytest.approx(20 / 100)
    assert iou(a, a) == 1.0
    assert iou(np.zeros((3, 3)), np.zeros((3, 3))) == 0.0
    with pytest.raises(ValueError, match="differ in shape"):
        iou(a, b[:5])


def test_episode_metrics_and_summary():
    t = np.arange(0, 1, 0.01)[:, None]
    ok = episode_metrics(np.hstack([t, t, t]), 0.01, True, 4.2, 4.2, iou=80.0)
    bad = episode_metrics(np.hstack([t, t, t]), 0.01, False, None, 10.0, iou=40.0)
    assert ok["success"] and ok["time_to_complete"] == 4.2 and ok["avg_jerk"] == pytest.approx(0, abs=1e-6)
    assert math.isnan(bad["time_to_complete"])
    s = summarize([ok, bad])
    assert s["episodes"] == 2
    assert s["success_rate"] == (50.0, 50.0)
    assert s["time_to_complete"] == (4.2, 0.0)  # failures have no completion time
    assert s["iou"] == (60.0, 20.0)
    table = format_table({"expert": s})
    assert "success_rate" in table and "50.0 +- 50.0" in table
