"""Which wavefronts a sensor does not see (goes past the paper, which says the iQuad's
unseen modes "have not been identified yet").

For each sensor, the Jacobian ``J = I'(0)`` at a flat wavefront is built exactly, one
pupil pixel at a time (``Sensor.jacobian``); piston, invisible to every phase mask, is
projected out; the smallest singular values of ``J`` on the piston-free phases and their
right singular vectors are the weakest-seen modes. Each is named by its closest Zernike
mode. Where several singular values vanish (below 1e-8 of the largest: a true null
space, e.g. the x-roof, blind to every phase that varies along y only), the study
reports its dimension and the Zernike mode lying most completely inside it; the x-roof's
null space must contain the tilt along y: the check that the tool finds a known answer.

Each sensor is one work unit of a :class:`fwfs_rt.cluster.Sweep` (this process, a local
Dask cluster or an existing one); with the default estimated FFTW plans a unit's results
are the same bit for bit wherever it ran.
"""

from __future__ import annotations

import functools
import pathlib
import sys
from dataclasses import dataclass, field

import numpy as np

from ..cluster import Sweep
from ..modes import NOLL_NAMES, name_mode, zernike_basis
from ..pupil import disc_pupil
from ..sensor import Sensor
from ._common import catalogue, pick_sensors, write_csv

__all__ = ["UnseenModes", "unseen_modes", "write_outputs", "table"]


@dataclass
class UnseenModes:
    """Per sensor: ``sigmas[name]`` all singular values / the largest (decreasing),
    ``modes[name]`` the `count` weakest modes as (count, N, N) maps (weakest first),
    ``names[name]`` their closest Zernike mode and its energy fraction,
    ``null_dimension[name]`` the number of singular values below `NULL_TOL` and
    ``null_zernike[name]`` the Zernike mode with the largest energy fraction inside that
    null space (None when it is empty), ``weakest_seen[name]`` the smallest singular
    value above the null space with its closest Zernike mode and energy fraction."""

    N: int
    D: float
    count: int
    pupil: np.ndarray
    sigmas: dict = field(default_factory=dict)
    modes: dict = field(default_factory=dict)
    names: dict = field(default_factory=dict)
    null_dimension: dict = field(default_factory=dict)
    null_zernike: dict = field(default_factory=dict)
    weakest_seen: dict = field(default_factory=dict)


NULL_TOL = 1e-8   # relative singular value below which a mode is unseen (float64 rounding ~1e-15)


def piston_free_basis(n: int) -> np.ndarray:
    """(n, n-1) orthonormal basis of the vectors with zero mean (a Householder reflection
    of the constant vector)."""
    e = np.ones(n) / np.sqrt(n)
    v = e.copy()
    v[0] += 1.0
    H = np.eye(n) - 2.0 * np.outer(v, v) / (v @ v)   # H e = -e_0
    return H[:, 1:]


def _sensor_modes(N: int, D: float, count: int, planner: str, name: str) -> dict:
    """One sensor (a work unit): the Jacobian's SVD and what the study reads from it."""
    pupil = disc_pupil(N, D)
    on = pupil > 0
    zb = zernike_basis(pupil)
    J, index = Sensor(pupil, catalogue(N, D)[name], dtype="float64", planner=planner).jacobian()
    B = piston_free_basis(index.size)
    _, s, vt = np.linalg.svd(J @ B, full_matrices=False)
    weak = (B @ vt[::-1][:count].T).T          # weakest first, on the pupil pixels
    maps = np.zeros((count, N, N))
    maps[:, on] = weak
    out = dict(sigmas=s / s[0], modes=maps, names=[name_mode(w, zb) for w in weak])
    null = vt[s / s[0] < NULL_TOL]                # rows: null vectors in the B basis
    out["null_dimension"] = int(null.shape[0])
    if null.shape[0]:
        frac = np.sum((null @ (B.T @ zb[1:].T)) ** 2, axis=0)   # Zernikes 2.. (no piston)
        j = int(np.argmax(frac))
        out["null_zernike"] = (NOLL_NAMES.get(j + 2, f"Z{j + 2}"), float(frac[j]))
    else:
        out["null_zernike"] = None
    k = null.shape[0]
    if k < s.size:
        v = B @ vt[s.size - 1 - k]
        z, f = name_mode(v, zb)
        m = np.zeros((N, N))
        m[on] = v
        out["weakest_seen"] = (float(s[s.size - 1 - k] / s[0]), z, f, mean_frequency(m, D))
    return out


def unseen_modes(N: int = 128, D: float = 32, names=None, count: int = 4,
                 progress=True, planner: str = "estimate", workers: int = 1,
                 scheduler=None) -> UnseenModes:
    """The weakest modes of each sensor (module docstring); planner: the sensors' FFTW
    planning (``"estimate"``, the default, gives the same plans, hence the same rounding,
    in every process).

    Each sensor is one work unit of a :class:`fwfs_rt.cluster.Sweep` of `workers`
    processes (1: this process) or at `scheduler`: the results are the same bit for bit
    wherever they ran (with estimated plans). `progress` shows a bar of the sensors done
    and then one line per sensor."""
    pupil, _, names = pick_sensors(N, D, names)
    res = UnseenModes(N, D, count, pupil)
    unit = functools.partial(_sensor_modes, int(N), float(D), int(count), planner)
    with Sweep(workers, scheduler) as sweep:
        runs = sweep.map(unit, names, progress=progress, label="unseen-modes", unit="sensor")
    for name, r in zip(names, runs):
        for key in ("sigmas", "modes", "names", "null_dimension", "null_zernike"):
            getattr(res, key)[name] = r[key]
        if "weakest_seen" in r:
            res.weakest_seen[name] = r["weakest_seen"]
    if progress:
        for name in names:
            print(f"{name}: {_summary(res, name)}", file=sys.stderr)
    return res


def mean_frequency(phase_map, D: float) -> float:
    """Power-weighted mean spatial frequency of a phase map [cycles per pupil]; the
    grid's Nyquist limit is D/2."""
    n = phase_map.shape[0]
    p = np.abs(np.fft.fft2(phase_map)) ** 2
    k = np.fft.fftfreq(n) * n * (D / n)
    rho = np.hypot(k[:, None], k[None, :])
    return float(np.sum(rho * p) / np.sum(p))


def _summary(res: UnseenModes, name: str) -> str:
    if res.null_dimension[name]:
        z, f = res.null_zernike[name]
        return f"null space of dimension {res.null_dimension[name]}, holding {f:.0%} of {z}"
    sigma, z, f, nu = res.weakest_seen[name]
    return (f"no null space; weakest sigma/sigma_max {sigma:.2e} (closest Zernike {z}, {f:.0%}; "
            f"mean frequency {nu:.1f} cycles/pupil)")


def write_outputs(res: UnseenModes, out_dir) -> list[pathlib.Path]:
    from ..plots import mode_gallery

    out = pathlib.Path(out_dir)
    rows = []
    for name in res.sigmas:
        s = res.sigmas[name][::-1]
        for k in range(res.count):
            z, frac = res.names[name][k]
            rows.append([name, k + 1, f"{s[k]:.6e}", z, f"{frac:.4f}", res.null_dimension[name]])
    csv_path = write_csv(out / "unseen_modes.csv",
                         ["sensor", "rank_from_weakest", "sigma_over_sigma_max", "closest_zernike",
                          "energy_fraction", "null_dimension"], rows)
    modes = {n: (res.modes[n], res.sigmas[n][::-1][:res.count]) for n in res.modes}
    p = mode_gallery(modes, res.pupil, out / "unseen_modes.png",
                     f"Weakest-seen modes at a flat wavefront (piston removed), N = {res.N}, "
                     f"D = {res.D:g}: right singular vectors of the Jacobian")
    return [csv_path, p]


def table(res: UnseenModes) -> str:
    lines = ["| sensor | null-space dimension | Zernike most inside it | weakest seen "
             "sigma/sigma_max | its closest Zernike (energy) | its mean frequency "
             "[cycles/pupil] |", "|---|---|---|---|---|---|"]
    for name in res.sigmas:
        k = res.null_dimension[name]
        nz = res.null_zernike[name]
        inside = f"{nz[0]} ({nz[1]:.0%})" if nz else "-"
        sigma, z, f, nu = res.weakest_seen[name]
        lines.append(f"| {name} | {k} | {inside} | {sigma:.2e} | {z} ({f:.0%}) | {nu:.1f} |")
    return "\n".join(lines)
