"""What the studies share: picking catalogue sensors, writing a CSV."""

from __future__ import annotations

import csv
import functools
import pathlib

from .. import masks as masks_mod
from ..pupil import disc_pupil


def write_csv(path, header, rows) -> pathlib.Path:
    """Write `rows` under `header` to `path` (its folder created); returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


@functools.lru_cache(maxsize=2)
def catalogue(N: int, D: float) -> dict:
    """``masks.catalogue(N, D)``, built once per process (a worker runs many units on
    one grid); the masks are read, never written."""
    return masks_mod.catalogue(N, D)


def pick_sensors(N: int, D: float, names):
    """The pupil, the catalogue for (N, D) and the chosen names (default: all);
    ValueError naming the unknown ones."""
    pupil = disc_pupil(N, D)
    catalogue = masks_mod.catalogue(N, D)
    names = list(catalogue) if names is None else list(names)
    unknown = [n for n in names if n not in catalogue]
    if unknown:
        raise ValueError(f"names: unknown sensors {unknown}; expected some of {list(catalogue)}")
    return pupil, catalogue, names
