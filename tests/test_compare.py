"""training.compare: means over seeds at the checkpoints every run shares, and the convergence epochs."""

from __future__ import annotations

import csv

import pytest

from training import compare
from training.evaluate import stats
from training.learning_curve import write_rows


def curve_row(epoch: int, success: float, val: float, minutes: float) -> dict:
    return {
        "epoch": epoch,
        "step": 57.0 * epoch,
        "train_minutes": minutes,
        "val_action_mse": val,
        "episodes": 20.0,
        "success_rate_%": success,
        "success_ci95_lo": 0.0,
        "success_ci95_hi": 100.0,
        "avg_jerk": 40.0,
        "time_to_complete": 9.0,
        "insertion_depth": success / 1000,
    }


def write_run(directory, name: str, rows: list[dict], val_curve: list[tuple[int, float]]) -> None:
    write_rows(rows, directory / f"{name}.csv")
    with open(directory / f"{name}.metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["epoch", "step", "seconds", "val_action_mse"])
        for epoch in range(1, 61):
            w.writerow([epoch - 1, 57 * epoch, 30, dict(val_curve).get(epoch, "")])


@pytest.fixture
def comparison(tmp_path):
    vals = [(5, 0.05), (30, 0.006), (45, 0.004), (60, 0.003)]
    write_run(tmp_path, "dp_s0", [curve_row(30, 40, 0.006, 15), curve_row(60, 80, 0.003, 30)], vals)
    write_run(tmp_path, "dp_s1", [curve_row(30, 60, 0.006, 16), curve_row(60, 70, 0.003, 32)], vals)
    slow = [(5, 0.05), (30, 0.01), (60, 0.0045)]
    write_run(  # an extra checkpoint at epoch 15, which the other runs lack: left out of every mean
        tmp_path,
        "dpag_paper_s0",
        [curve_row(15, 90, 0.02, 20), curve_row(30, 20, 0.01, 40), curve_row(60, 30, 0.0045, 80)],
        slow,
    )
    write_run(tmp_path, "dpag_paper_s1", [curve_row(30, 50, 0.01, 42), curve_row(60, 60, 0.0045, 84)], slow)
    return tmp_path


def test_means_are_over_the_checkpoints_every_run_shares(comparison):
    runs = compare.load_runs(comparison)
    assert compare.common_epochs(runs) == [30, 60]
    rows = compare.summary_rows(runs, compare.variants_in_order(runs, ["dpag_paper", "dp"]))
    assert [(r["variant"], r["epoch"]) for r in rows] == [
        ("dpag_paper", 30),
        ("dpag_paper", 60),
        ("dp", 30),
        ("dp", 60),
    ]
    dp30 = rows[2]
    assert dp30["success_rate_%_mean"] == pytest.approx(50.0)
    assert dp30["success_rate_%_std"] == pytest.approx(14.1421, rel=1e-4)  # sample std of 40 and 60
    assert dp30["insertion_depth_mean"] == pytest.approx(0.05)
    assert rows[0]["success_rate_%_mean"] == pytest.approx(35.0)  # 20 and 50; the 90 at epoch 15 is not counted


def test_convergence_epochs_per_seed(comparison):
    runs = compare.load_runs(comparison)
    conv = {(c["variant"], c["seed"]): c for c in compare.convergence_rows(runs, 0.005, 50.0)}
    assert conv[("dp", 0)]["epochs_to_val_threshold"] == 45
    assert conv[("dpag_paper", 0)]["epochs_to_val_threshold"] == 60
    assert conv[("dp", 0)]["epochs_to_success_threshold"] == 60
    assert conv[("dp", 1)]["epochs_to_success_threshold"] == 30
    assert conv[("dpag_paper", 0)]["epochs_to_success_threshold"] is None  # 90% came only at the unshared epoch 15
    assert conv[("dp", 1)]["minutes_per_epoch"] == pytest.approx(32 / 60)


def test_cli_writes_the_tables_and_the_plot(comparison, capsys):
    assert compare.main([str(comparison), "--val-threshold", "0.005", "--order", "dp"]) == 0
    for name in ("summary.csv", "convergence.csv", "summary.md", "summary.png"):
        assert (comparison / name).stat().st_size > 0
    out = capsys.readouterr().out
    assert "| dp | 30 | 0 1 | 50.0 ± 14.1 |" in out
    assert "| dpag_paper | 60.0 ± 0.0 | 30.0 ± 0.0 (1/2 seeds) |" in out  # only seed 1 reaches 50%


def test_a_curve_without_its_validation_curve_is_refused(comparison):
    (comparison / "dp_s1.metrics.csv").unlink()
    with pytest.raises(SystemExit, match="dp_s1.csv has no dp_s1.metrics.csv beside it"):
        compare.load_runs(comparison)


def test_paired_episodes_difference_interval_and_discordant_seeds(tmp_path, capsys):
    from sim_robot.run import write_labelled_rows
    from training import paired

    path = tmp_path / "episodes.csv"
    write_labelled_rows(str(path), [{"label": "a", "seed": s, "success": s != 3} for s in range(8)])  # 7 of 8
    write_labelled_rows(str(path), [{"label": "b", "seed": s, "success": s < 3} for s in range(1, 9)])  # seeds 1-8
    write_labelled_rows(str(path), [{"label": "b", "seed": s, "success": s < 4} for s in range(1, 9)])  # replaced
    xa, xb, seeds = paired.paired_successes(path, "a", "b")
    assert seeds == list(range(1, 8)) and xa.sum() == 6 and xb.sum() == 3  # b: seeds 1, 2, 3
    lo, hi = stats.bootstrap_difference(xa, xb)
    assert lo < 100 * (xb - xa).mean() < hi and -100 <= lo < -42.9 < hi <= 100
    assert stats.bootstrap_difference(xa, xa) == (0.0, 0.0)
    assert paired.main([str(path), "--a", "a", "--b", "b"]) == 0
    out = capsys.readouterr().out
    assert "-42.9 points" in out and "discordant seeds: 4 only a, 1 only b" in out


def test_paired_episodes_over_training_seeds_per_seed_mean_and_both_intervals(tmp_path, capsys):
    from sim_robot.run import write_labelled_rows
    from training import paired

    path = tmp_path / "episodes.csv"
    for k, (a_ok, b_ok) in enumerate([(8, 6), (7, 6), (8, 4)]):  # b - a: -20, -10, -40 points over 10 episodes
        write_labelled_rows(str(path), [{"label": f"a_s{k}", "seed": s, "success": s < a_ok} for s in range(10)])
        write_labelled_rows(str(path), [{"label": f"b_s{k}", "seed": s, "success": s < b_ok} for s in range(10)])
    pairs = [paired.paired_successes(path, f"a_s{k}", f"b_s{k}")[:2] for k in range(3)]
    lo, hi = stats.bootstrap_over_seeds_and_episodes(pairs)
    assert -100 <= lo < -23.3 < hi <= 0  # b never beats a on any episode: the interval stays at or below 0
    assert stats.bootstrap_over_seeds_and_episodes([(x, x) for x, _ in pairs]) == (0.0, 0.0)
    assert paired.main([str(path), "--a", "a", "--b", "b", "--training-seeds", "0", "1", "2"]) == 0
    out = capsys.readouterr().out
    mean, t_lo, t_hi = stats.paired_t_interval([-20.0, -10.0, -40.0])
    assert f"b - a over 3 training seeds: {mean:+.1f} points; 95% CI [{t_lo:+.1f}, {t_hi:+.1f}]" in out
    with pytest.raises(SystemExit, match="no episodes labelled 'a_s3'"):
        paired.main([str(path), "--a", "a", "--b", "b", "--training-seeds", "3"])


def test_paired_difference_per_training_seed_at_the_last_common_checkpoint(comparison):
    runs = compare.load_runs(comparison)
    (row,) = compare.paired_rows(runs, ["dp", "dpag_paper"])
    # epoch 60: seed 0 30 - 80, seed 1 60 - 70
    assert (row["epoch"], row["seeds"], row["differences"]) == (60, "0 1", "-50.0 -10.0")
    assert row["mean_difference"] == -30.0
    # t(0.975, 1 df) = 12.706; std of (-50, -10) = 28.28; half-width 12.706 * 28.28 / sqrt(2) = 254.1
    assert row["ci95_lo"] == pytest.approx(-30 - 254.12, abs=0.1) and row["ci95_hi"] == pytest.approx(224.12, abs=0.1)
    assert stats.paired_t_interval([4.0])[1] != stats.paired_t_interval([4.0])[1]  # NaN: one pair, no interval
    mean, lo, hi = stats.paired_t_interval([-10.0, 5.0, -5.0])  # docs/results.md's DP-AG paper - DP on peg_in_hole
    assert (round(mean, 1), round(lo, 1), round(hi, 1)) == (-3.3, -22.3, 15.6)
