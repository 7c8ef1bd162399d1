"""training.report: every marked figure in the README and docs/ is what the per-episode CSVs give."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from training import report
from training.evaluate import stats

REPO = Path(__file__).resolve().parents[1]


def test_every_figure_in_the_docs_matches_its_csvs():
    assert report.check(REPO) == []


def test_every_figure_is_placed_in_some_doc():
    text = "".join((REPO / rel).read_text() for rel in report.DOCS)
    placed = {m["name"] for m in report.MARKER.finditer(text)}
    assert placed == set(report.FIGURES)


@pytest.fixture
def checkout(tmp_path):
    for rel in report.DOCS:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(REPO / rel, tmp_path / rel)
    shutil.copytree(REPO / "results", tmp_path / "results")
    return tmp_path


def flip_one_success(path: Path, label: str) -> None:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if r["label"] == label)
    row["success"] = "False" if row["success"] == "True" else "True"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_editing_one_success_in_a_csv_fails_the_check_naming_the_figure(checkout):
    flip_one_success(checkout / "results/image/dp_vs_dpag_episodes.csv", "dpag_s1")
    problems = report.check(checkout)
    assert "docs/results.md: figure image_dp_vs_dpag differs from its CSVs" in problems
    assert "README.md: figure image_dp_vs_dpag_headline differs from its CSVs" in problems
    assert not any("jpeg_vs_raw" in p or "few_step" in p for p in problems)
    assert report.main(["--check", "--root", str(checkout)]) == 1
    assert report.main(["--root", str(checkout)]) == 0  # regenerated: the docs follow the CSVs again
    assert report.check(checkout) == []


def test_an_unknown_figure_name_is_refused(checkout):
    readme = checkout / "README.md"
    readme.write_text(readme.read_text() + "\n<!--report:no_such_figure--><!--/report:no_such_figure-->\n")
    with pytest.raises(KeyError, match="unknown figure 'no_such_figure'"):
        report.check(checkout)


def test_the_exact_paired_bootstrap_matches_a_large_resampling():
    rng = np.random.default_rng(3)
    xa = (rng.random(40) < 0.7).astype(float)
    xb = (rng.random(40) < 0.6).astype(float)
    lo, hi = stats.exact_paired_bootstrap(xa, xb)
    d = xb - xa
    means = 100 * d[rng.integers(0, 40, (200_000, 40))].mean(axis=1)
    # within half of one grid step (100 / 40 = 2.5 points) of a 200,000-draw bootstrap
    assert abs(lo - np.percentile(means, 2.5)) < 1.25 and abs(hi - np.percentile(means, 97.5)) < 1.25
    assert lo < 100 * d.mean() < hi
    assert stats.exact_paired_bootstrap(xa, xa) == (0.0, 0.0)
    # one discordant pair in 50: N- ~ Binomial(50, 0.02), whose 97.5% quantile is 3 (-6 points) and 2.5% is 0
    assert stats.bootstrap_difference(np.r_[np.ones(48), 1, 0], np.r_[np.ones(48), 0, 0]) == (-6.0, 0.0)


def test_the_seed_sets_are_declared_once_and_name_every_range():
    from sim_robot import ledger

    sets, final = ledger.seed_sets()
    assert {s.name: (s.first, s.last) for s in sets} == {
        "demonstrations": (0, 999),
        "validation": (1000, 1099),
        "spent": (2000, 2049),
        "final": (2050, 2099),
    }
    assert final == "final"
    assert ledger.seed_set_of(1000, 100) == "validation" and ledger.seed_set_of(1050, 51) == "other"
    assert ledger.seed_set_of(2050, 50) == "final" and ledger.seed_set_of(2000, 50) == "spent"
    # a run across the final set's edge spends it: it is not a way around the refusal
    assert ledger.seed_set_of(2049, 51) == "final" and ledger.seed_set_of(2000, 100) == "final"
    assert ledger.seed_set_of(2099, 5) == "final" and ledger.seed_set_of(2100, 5) == "other"


def test_the_ledger_refuses_a_second_final_scoring_without_a_reason(tmp_path):
    from sim_robot import ledger

    book = tmp_path / "ledger.csv"
    row = {"manifest_sha256": "ab" * 32, "model": "m/1", "task": "pusht", "seeds": "2050-2099", "episodes": 50}
    ledger.check_scoring("ab" * 32, "final", None, book)  # nothing scored yet
    ledger.record({**row, "seed_set": "final", "label": "first"}, book)
    ledger.record({**row, "seed_set": "validation", "label": "val"}, book)
    with pytest.raises(ledger.LedgerRefusal, match="'first'"):
        ledger.check_scoring("ab" * 32, "final", None, book)
    ledger.check_scoring("ab" * 32, "final", "a reason", book)
    ledger.check_scoring("cd" * 32, "final", None, book)  # another bundle
    ledger.check_scoring("ab" * 32, "validation", None, book)  # validation seeds may be scored again
    assert [r["label"] for r in ledger.read_ledger(book)] == ["first", "val"]


def test_design_md_lines_are_reviewable():
    lines = (REPO / "docs/DESIGN.md").read_text().splitlines()
    assert max(len(line) for line in lines) <= 160
