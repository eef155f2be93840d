"""Optional dependencies. The core (sensor, masks, NOPE, mirror, MVM, PCuReD) needs numpy
and scipy alone; the rest comes as extras of the package:

    sim     aotools (phase screens), tqdm (progress), threadpoolctl (one BLAS thread in a
            sweep run in this process): the simulator, the studies, the demo
    plots   matplotlib: every figure
    taichi  taichi: the editable prototype (Sensor(..., backend="taichi"))
    fits    astropy: calibration files (fwfs_rt.calibration_file, Pipeline.save/load)
    cluster dask[distributed]: sweeps on a local or remote Dask cluster (fwfs_rt.cluster)
    all     all of the above

:func:`require` turns a missing one into an ImportError that names the extra to install.
"""

from __future__ import annotations

import importlib
import importlib.util

__all__ = ["EXTRAS", "require", "available", "progress_bar"]

#: The module each extra provides, by extra.
EXTRAS = {"sim": ("aotools", "tqdm", "threadpoolctl"), "plots": ("matplotlib",), "taichi": ("taichi",), "fits": ("astropy",),
          "cluster": ("distributed",)}


def available(module: str) -> bool:
    """True when `module` can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(module: str, extra: str, what: str):
    """Import and return `module`, or raise ImportError saying that `what` needs the
    package's `extra` (``pip install 'fwfs_rt[extra]'``)."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"{what} needs {module}, which is not installed: install the "
                          f"'{extra}' extra (pip install 'fwfs_rt[{extra}]') or "
                          f"'fwfs_rt[all]'") from e


def progress_bar(**kw):
    """A tqdm progress bar (the ``sim`` extra) with the keywords `kw`."""
    return require("tqdm", "sim", "progress bars").tqdm(**kw)
