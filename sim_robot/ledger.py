"""The scoring ledger: every closed-loop scoring that sim_robot.run makes is appended to one CSV.

A row names the bundle (its manifest sha256), the task, the episode seeds and the seed set they fall in
(``results/seeds.json``), the label, the commit and the date. A bundle is scored on the final set once: a second
scoring is refused unless a reason is given, and the reason goes into the ledger; the first scoring is the one
that counts.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SEEDS_FILE = REPO / "results" / "seeds.json"
DEFAULT_LEDGER = REPO / "results" / "ledger.csv"
LEDGER_ENV = "DPAG_LEDGER"  # another ledger file (the test suite's own, so tests never write results/)
FIELDS = ("date", "commit", "manifest_sha256", "model", "task", "seed_set", "seeds", "episodes", "label", "rescore")


class LedgerRefusal(Exception):
    """A bundle's second scoring on the final set, without a reason."""


@dataclass(frozen=True)
class SeedSet:
    name: str
    first: int
    last: int

    def holds(self, first: int, n: int) -> bool:
        return self.first <= first and first + n - 1 <= self.last


def seed_sets(path: Path = SEEDS_FILE) -> tuple[list[SeedSet], str]:
    """The declared seed sets and the name of the final one."""
    doc = json.loads(Path(path).read_text())
    sets = [SeedSet(name, int(s["first"]), int(s["last"])) for name, s in doc["sets"].items()]
    return sets, doc["final_set"]


def seed_set_of(first: int, n: int, path: Path = SEEDS_FILE) -> str:
    """The set that holds seeds first .. first + n - 1; the final set when the range reaches into it at all (a run
    across its edge spends it too); else "other"."""
    sets, final = seed_sets(path)
    held = next((s.name for s in sets if s.holds(first, n)), None)
    if held is not None:
        return held
    f = next(s for s in sets if s.name == final)
    return final if first <= f.last and first + n - 1 >= f.first else "other"


def ledger_path() -> Path:
    return Path(os.environ.get(LEDGER_ENV) or DEFAULT_LEDGER)


def current_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def read_ledger(path: Path) -> list[dict]:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def check_scoring(manifest: str, seed_set: str, rescore: str | None, path: Path | None = None) -> None:
    """Raise LedgerRefusal when ``manifest`` was scored on the final set before and no ``rescore`` reason is given."""
    _, final = seed_sets()
    if seed_set != final or rescore:
        return
    rows = read_ledger(path or ledger_path())
    earlier = [r for r in rows if r["manifest_sha256"] == manifest and r["seed_set"] == final]
    if earlier:
        first = earlier[0]
        raise LedgerRefusal(
            f"bundle {manifest[:12]} ({first['model']}) was scored on the {final} seeds on {first['date']} as "
            f"{first['label']!r}; that scoring counts. Give --rescore REASON to score it again (the reason is recorded)"
        )


def record(row: dict, path: Path | None = None) -> Path:
    """Append one scoring (FIELDS; date and commit filled in) to the ledger."""
    path = path or ledger_path()
    full = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": current_commit(),
        "rescore": "",
        **row,
    }
    missing = [k for k in FIELDS if k not in full]
    if missing:
        raise ValueError(f"a ledger row needs {missing}")
    new = not path.exists()
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        if new:
            w.writeheader()
        w.writerow({k: full[k] for k in FIELDS})
    return path


def served_manifest(info: dict, model: str) -> str:
    """The manifest sha256 of ``model`` in a server's info map (one model's, or the ``models`` listing)."""
    entries = info.get("models", [info])
    entry = next((m for m in entries if m.get("name") == model), None)
    if entry is None or not entry.get("manifest_sha256"):
        raise ValueError(f"the server's info names no manifest_sha256 for model {model!r}")
    return str(entry["manifest_sha256"])
