"""training.learning_curve: the success interval and the held-out-seed guard."""

from __future__ import annotations

import csv
import json

import pytest
import zarr

from training.evaluate.stats import wilson_interval
from training.learning_curve import check_held_out


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(16, 20)  # 80%: docs/results.md's [58, 92]
    assert round(lo) == 58 and round(hi) == 92
    assert wilson_interval(0, 20)[0] == 0.0 and round(wilson_interval(0, 20)[1]) == 16
    assert wilson_interval(20, 20)[1] == 100.0


def test_evaluation_seeds_overlapping_the_demonstrations_are_refused(tmp_path):
    data = tmp_path / "d.zarr"
    zarr.open_group(str(data), mode="w").attrs["seeds_tried"] = [0, 100]
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"data": {"path": str(data)}}))
    check_held_out(run, 1000, 20)  # held out: fine
    with pytest.raises(SystemExit, match="overlap the demonstrations' seeds 0..99: pick --seed >= 100"):
        check_held_out(run, 90, 20)


def test_n_action_steps_reaches_the_sync_run(monkeypatch, tmp_path):
    """--n-action-steps is the rows the evaluation executes per chunk: it must reach sim_robot.run's command."""
    from training import learning_curve as lc

    seen = {}

    def fake_run(cmd, log, env):
        seen["cmd"] = cmd
        out = cmd[cmd.index("--json") + 1]
        (tmp_path / "eval.json").write_text(json.dumps({"episodes": []}))
        assert out == str(tmp_path / "eval.json")

    monkeypatch.setattr(lc, "run_logged", fake_run)
    lc.sync_episodes("http://127.0.0.1:1", "candy_push", 2, 1000, tmp_path, ("--n-action-steps", "2"))
    cmd = seen["cmd"]
    assert cmd[cmd.index("--n-action-steps") + 1] == "2" and cmd[cmd.index("--pace") + 1] == "sync"


def test_run_csv_rows_replace_their_label(tmp_path):
    from sim_robot.run import write_summary_row

    path = tmp_path / "runs.csv"
    write_summary_row(str(path), {"label": "a", "success_rate_%": 10.0})
    write_summary_row(str(path), {"label": "b", "success_rate_%": 20.0, "episodes": 20})
    write_summary_row(str(path), {"label": "a", "success_rate_%": 30.0})
    rows = list(csv.DictReader(open(path, newline="")))
    assert [(r["label"], r["success_rate_%"]) for r in rows] == [("b", "20.0"), ("a", "30.0")]
    assert rows[0]["episodes"] == "20" and rows[1]["episodes"] == ""


def test_a_directory_without_a_run_is_named(tmp_path):
    from training import learning_curve as lc

    with pytest.raises(SystemExit, match="no config.json, not a training run directory"):
        lc.main([str(tmp_path), "--task", "candy_push"])
