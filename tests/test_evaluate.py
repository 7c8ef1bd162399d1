"""training.evaluate: aggregation, tables, plots on synthetic runs; one real miniature end-to-end evaluation.

The miniature run is the real pipeline (sim_robot.collect, training.train, training.export, uvicorn server.app:app,
sim_robot.run --pace sync --json) on one task with 2 demos, 1 epoch and one 2-second episode per method, then a
second call on the same OUT that must reuse everything, and a third with other training settings that must refuse.
"""

from __future__ import annotations

import csv
import json
import math

import pytest

from training.evaluate import plots, stats, workspace


# ---------------------------------------------------------------------------------------------- synthetic
def test_mean_std_is_sample_std_over_finite_values():
    m, s, n = stats.mean_std([1.0, 2.0, 3.0, float("nan"), None])
    assert (m, n) == (2.0, 3)
    assert s == pytest.approx(1.0)  # ddof 1
    assert stats.mean_std([4.0]) == (4.0, 0.0, 1)
    m, s, n = stats.mean_std([float("nan")])
    assert n == 0 and math.isnan(m) and math.isnan(s)
    assert stats.fmt_ms([1.0, 2.0, 3.0]) == "2.0 ± 1.0"
    assert stats.fmt_ms([]) == "-"


def test_epochs_to_threshold_and_not_reached():
    curve = [(1, 1.0), (2, 0.6), (3, 0.5), (4, 0.7), (5, 0.3)]
    assert stats.epochs_to_threshold(curve, 0.5) == 3  # first epoch at or below, even if it goes up again later
    assert stats.epochs_to_threshold(list(reversed(curve)), 0.5) == 3  # order of the input does not matter
    assert stats.epochs_to_threshold(curve, 0.1) is None
    assert stats.epochs_to_threshold([(1, float("nan")), (2, 0.2)], 0.5) == 2
    assert stats.fmt_epochs([2, 4]) == "3.0 ± 1.4"
    assert stats.fmt_epochs([None, None, None]) == "not reached"
    assert stats.fmt_epochs([6, None, None]) == "6.0 ± 0.0 (1/3 seeds)"


def synthetic_results() -> list[stats.RunResult]:
    """2 tasks x (dp, dpag) x 3 seeds. DP's val MSE decays as 1/epoch, DP-AG's twice as fast on candy_push and
    never below 0.5 on painting (DP-AG's curves differ by 1 % per seed). Success: candy_push DP 40/50/60,
    DP-AG 70/80/90; painting DP 80, DP-AG 20."""
    out = []
    for seed in range(3):
        for task, method, succ, val in (
            ("candy_push", "dp", 40 + 10 * seed, lambda e: 1.0 / e),
            ("candy_push", "dpag", 70 + 10 * seed, lambda e: 0.5 / e),
            ("painting", "dp", 80, lambda e: 1.0 / e),
            ("painting", "dpag", 20, lambda e: 0.5 + 1.0 / e),
        ):
            curve = [(e, val(e) * (1 + 0.01 * seed * (method == "dpag"))) for e in range(1, 11)]
            path = [[0.1 * k, 0.05 * k * (1 if method == "dp" else -1)] for k in range(20)]
            out.append(
                stats.RunResult(
                    task,
                    method,
                    seed,
                    success=float(succ),
                    avg_jerk=10.0 + seed,
                    iou=50.0 + seed,
                    time_to_complete=float(seed + 5),
                    val_curve=curve,
                    paths=[(path, True), (path[::-1], False)],
                )
            )
    return out


def test_thresholds_aggregate_table_csv_and_verdicts(tmp_path):
    results = synthetic_results()
    thr = stats.thresholds(results, 2.0, None)
    assert thr["candy_push"] == pytest.approx(0.2)  # 2 x DP's final 0.1
    assert stats.thresholds(results, 2.0, 0.25) == {"candy_push": 0.25, "painting": 0.25}

    rows = stats.aggregate(results, thr)
    by = {(r["task"], r["variant"]): r for r in rows}
    m, s, n = by[("candy_push", "dpag")]["success"]
    assert (m, n) == (80.0, 3) and s == pytest.approx(10.0)
    # DP reaches 2x its own final MSE (0.2) at epoch 5 on every seed, DP-AG at epoch 3; painting's DP-AG never
    assert by[("candy_push", "dp")]["epochs_to_threshold"] == [5, 5, 5]
    assert by[("candy_push", "dpag")]["epochs_to_threshold"] == [3, 3, 3]
    assert by[("painting", "dpag")]["epochs_to_threshold"] == [None, None, None]

    md = stats.markdown_table(rows)
    assert "| candy_push | DP-AG | 3 | 80.0 ± 10.0 | 11.0 ± 1.0 | 51.0 ± 1.0 | 6.00 ± 1.00 |" in md
    assert "| painting | DP-AG | 3 | 20.0 ± 0.0 |" in md and "not reached" in md

    v = stats.verdicts(rows)
    assert v[0].startswith("candy_push: DP-AG beats DP on success") and "DP-AG/DP = 0.60" in v[0]
    assert v[1].startswith("painting: DP-AG does not beat DP on success")

    stats.write_csv(rows, tmp_path / "results.csv")
    got = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert [(r["task"], r["variant"]) for r in got] == [
        ("candy_push", "dp"),
        ("candy_push", "dpag"),
        ("painting", "dp"),
        ("painting", "dpag"),
    ]
    assert float(got[1]["success_mean"]) == 80.0 and float(got[1]["success_std"]) == pytest.approx(10.0)
    assert got[1]["epochs_to_threshold_per_seed"] == "3 3 3" and got[3]["epochs_to_threshold_per_seed"] == "- - -"
    assert got[3]["seeds_reaching_threshold"] == "0"
    stats.write_runs_csv(results, thr, tmp_path / "runs.csv")
    assert len(list(csv.DictReader(open(tmp_path / "runs.csv")))) == 12


def test_plots_are_written(tmp_path):
    results = synthetic_results()
    thr = stats.thresholds(results, 2.0, None)
    rows = stats.aggregate(results, thr)
    plots.plot_success_jerk(rows, tmp_path / "a.png")
    plots.plot_val_mse(results, thr, tmp_path / "b.png")
    plots.plot_trajectories(results, tmp_path / "c.png")
    plots.plot_ablation([r for r in rows if r["task"] == "candy_push"], tmp_path / "d.png")
    for name in "abcd":
        data = (tmp_path / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_load_run_reads_the_run_json_and_metrics_csv(tmp_path):
    eval_json = tmp_path / "e.json"
    eval_json.write_text(
        json.dumps(
            {
                "episodes": [
                    {"success": True, "avg_jerk": 2.0, "iou": None, "time_to_complete": 4.0, "ee_xy": [[0, 0], [1, 1]]},
                    {"success": False, "avg_jerk": 4.0, "iou": None, "time_to_complete": None, "ee_xy": [[0, 0]]},
                ]
            }
        )
    )
    mc = tmp_path / "metrics.csv"
    mc.write_text("epoch,step,val_action_mse\n0,5,\n1,10,0.5\n2,15,nan\n3,20,0.25\n")
    r = stats.load_run("candy_push", "dp", 0, eval_json, mc)
    assert r.success == 50.0 and r.avg_jerk == 3.0 and r.time_to_complete == 4.0 and math.isnan(r.iou)
    assert r.val_curve == [(2, 0.5), (4, 0.25)] and r.final_val == 0.25
    assert r.paths[0] == ([[0, 0], [1, 1]], True)


def test_bad_arguments_name_what_is_wrong(capsys):
    with pytest.raises(SystemExit):
        workspace.parse_args(["--out", "x", "--tasks", "juggling"])
    assert "juggling" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="unknown group"):
        workspace.ablation_variants("gamma,nope")
    assert workspace.ablation_variants("tau") == ["dpag-tau0.2", "dpag-tau1.5"]
    assert len(workspace.ablation_variants("all")) == 11 and workspace.ablation_variants("none") == []


def test_resume_forgets_metrics_rows_after_the_checkpoint(tmp_path):
    import torch

    latest = tmp_path / "latest.pt"
    torch.save({"epoch": 1}, latest)
    mc = tmp_path / "metrics.csv"
    mc.write_text("epoch,step,val_action_mse\n0,5,0.9\n1,10,0.5\n2,15,0.4\n")
    workspace.drop_rows_after_checkpoint(mc, latest)
    assert mc.read_text() == "epoch,step,val_action_mse\n0,5,0.9\n1,10,0.5\n"


# ---------------------------------------------------------------------------------------------- end to end
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_miniature_end_to_end_then_resume(tmp_path, capsys):
    out = tmp_path / "ev"
    argv = [
        "--out",
        str(out),
        "--tasks",
        "peg_in_hole",
        "--seeds",
        "1",
        "--demos",
        "2",
        "--epochs",
        "1",
        "--episodes",
        "1",
        "--time-limit",
        "2",
        "--batch-size",
        "64",
        "--ablations",
        "none",
        "--val-batches",
        "1",
    ]
    assert workspace.main(argv) == 0
    printed = capsys.readouterr().out
    assert "| peg_in_hole | DP | 1 |" in printed and "| peg_in_hole | DP-AG | 1 |" in printed
    for name in ("results.md", "results.csv", "runs.csv", "success_jerk.png", "val_mse.png", "trajectories.png"):
        assert (out / name).stat().st_size > 0, name
    for method in ("dp", "dpag"):
        doc = json.loads((out / "evals" / f"peg_in_hole_{method}_s0.json").read_text())
        assert doc["model"] == f"peg_in_hole_{method}_s0" and doc["pace"] == "sync"
        (ep,) = doc["episodes"]
        assert ep["seed"] == 100_000 and ep["metrics"]["success"] in (True, False)
        # a 2 s episode at 10 Hz: the reset observation plus 20 ticks, each an (x, y) inside the cell
        assert len(ep["ee_xy"]) == 21 and all(len(p) == 2 and abs(p[0]) < 2 and abs(p[1]) < 2 for p in ep["ee_xy"])
        cfg = json.loads((out / "runs" / "peg_in_hole" / method / "s0" / "config.json").read_text())
        assert cfg["policy"]["algo"] == method and cfg["train"]["lr"] == 1e-3 and cfg["train"]["epochs"] == 1
        assert (
            json.loads((out / "models" / f"peg_in_hole_{method}_s0" / "1" / "model.json").read_text())["algo"] == method
        )
    before = {p: p.stat().st_mtime_ns for p in (out / "evals").iterdir()}

    assert workspace.main(argv) == 0  # everything is found finished: nothing reruns
    printed = capsys.readouterr()
    assert " done in " not in printed.out + printed.err
    assert {p: p.stat().st_mtime_ns for p in (out / "evals").iterdir()} == before

    other = list(argv)
    other[other.index("--epochs") + 1] = "2"
    with pytest.raises(SystemExit, match="epochs"):  # other training settings: refuse to mix them in one OUT
        workspace.main(other)
