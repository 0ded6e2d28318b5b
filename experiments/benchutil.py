"""What every benchmark script shares."""

from __future__ import annotations

import csv
import os


def write_csv(path: str | None, rows: list[dict]) -> None:
    """Write `rows` (dicts with the same keys) to `path` as CSV; no-op without a path or rows."""
    if not path or not rows:
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
