"""Result rows (a list of dicts) to CSV: the one format of every CSV under results/ (floats to 6 significant
digits, None as an empty cell)."""

from __future__ import annotations

import csv
from pathlib import Path


def write_csv_rows(rows: list[dict], path: Path | str, fields: list[str] | None = None) -> None:
    """Columns: ``fields``, or every key in first-seen order."""
    fields = fields or list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else f"{v:.6g}" if isinstance(v, float) else v for k, v in r.items()})
