"""Writing a study's table as CSV."""

from __future__ import annotations

import csv
import pathlib


def write_csv(path, header, rows) -> pathlib.Path:
    """Write `rows` under `header` to `path` (its folder created); returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path
