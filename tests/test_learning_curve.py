"""training.learning_curve: the success interval and the held-out-seed guard."""

from __future__ import annotations

import json

import pytest
import zarr

from training.learning_curve import check_held_out, wilson_interval


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(16, 20)  # 80%: the README's [58, 92]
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
