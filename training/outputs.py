"""How every file under results/ (and a run's plots) is written: one CSV format and one headless pyplot."""

from __future__ import annotations

import csv
from pathlib import Path


def write_csv_rows(rows: list[dict], path: Path | str, fields: list[str] | None = None) -> None:
    """Columns: ``fields``, or every key in first-seen order; floats to 6 significant digits, None empty. The
    folder is made if missing."""
    fields = fields or list(dict.fromkeys(k for r in rows for k in r))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else f"{v:.6g}" if isinstance(v, float) else v for k, v in r.items()})


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display), imported only when a plot is made."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
