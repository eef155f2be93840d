"""The deformable mirror in Fried geometry (docs/spec.md section 5), from the C++ core.

``n x n`` subapertures span the pupil's bounding box on its grid (pitch = box/n
pixels); ``(n+1) x (n+1)`` actuators sit at the subaperture corners, the active ones
being those whose bilinear footprint touches the pupil. On the detector-sampled grid
of a sensor with a D-pixel pupil, ``n = D`` puts one actuator at every pixel corner.
"""

from __future__ import annotations

import numpy as np

from . import _core
from ._checks import integer, out_array, real_array, real_number

__all__ = ["FriedDM"]


class FriedDM:
    """Fried-geometry mirror.

    n: subapertures across the pupil. pupil: (M, M) real array (any grid: detector-sampled
    for a reconstructor, finer for a simulator). influence: ``"bilinear"`` (default) or
    ``"gaussian"`` with `coupling` (influence at the neighbouring actuator, in (0, 1);
    default the core's ``MirrorOptions::coupling``, 0.15).
    regularisation: Tikhonov weight of the fit, relative to the mean of diag(H^T H).
    active: an (n+1, n+1) boolean map forcing the active actuators (e.g. another
    mirror's ``.active``, so that a fine-grid simulator mirror and the reconstructor's
    take the same commands); default: those whose footprint touches the pupil.
    shift: (dy, dx) [grid pixels] moves every actuator (the mirror as a misregistered
    sensor sees it; the active actuators stay those of the unshifted mirror).
    frozen: flat indices i (n+1) + j of active actuators that do not move (stuck): the
    pipeline's commands fit leaves them alone (:mod:`fwfs_rt.pipeline`).
    Phases in [rad] per unit command.
    """

    def __init__(self, n: int, pupil, influence: str = "bilinear", coupling: float | None = None,
                 regularisation: float = 1e-6, dtype="float64", active=None, shift=(0.0, 0.0), frozen=None):
        n = integer("n", n, minimum=1)
        p = np.asarray(pupil)
        if p.ndim != 2 or p.shape[0] != p.shape[1] or p.shape[0] < 2:
            raise ValueError(f"pupil: expected a square (M, M) real array, got shape {p.shape}")
        self._dtype = np.dtype(dtype)
        if self._dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
        pupil = real_array("pupil", p, p.shape, self._dtype)
        if influence not in ("bilinear", "gaussian"):
            raise ValueError(f"influence: expected 'bilinear' or 'gaussian', got {influence!r}")
        if influence == "gaussian":
            if coupling is None:
                coupling = _core.DEFAULT_COUPLING        # the core's one default
            coupling = real_number("coupling", coupling, minimum=0.0, maximum=1.0, strict_minimum=True)
            if coupling >= 1.0:
                raise ValueError(f"coupling: expected a number in (0, 1), got {coupling}")
        elif coupling is not None:
            raise ValueError("coupling: only the 'gaussian' influence takes a coupling")
        regularisation = real_number("regularisation", regularisation, minimum=0.0)
        act = []
        if active is not None:
            a = np.asarray(active, dtype=bool)
            if a.shape != (n + 1, n + 1):
                raise ValueError(f"active: expected a boolean ({n + 1}, {n + 1}) map, got shape {a.shape}")
            act = [int(v) for v in np.flatnonzero(a.ravel())]
            if not act:
                raise ValueError("active: needs at least one active actuator")
        if not isinstance(shift, (tuple, list, np.ndarray)) or len(shift) != 2:
            raise ValueError(f"shift: expected (dy, dx) [grid pixels], got {shift!r}")
        shift = tuple(real_number("shift", v, minimum=-_core.MAX_MIRROR_SHIFT, maximum=_core.MAX_MIRROR_SHIFT)
                      for v in shift)
        fro = []
        if frozen is not None:
            f = np.asarray(frozen)
            if f.ndim != 1 or (f.size and f.dtype.kind not in "iu"):
                raise ValueError(f"frozen: expected a 1-D array of actuator indices i (n+1) + j, got {frozen!r}")
            fro = sorted({int(v) for v in f})
        cls = _core.FriedDMF32 if self._dtype == np.float32 else _core.FriedDMF64
        self._core = cls(n, pupil, influence, coupling, regularisation, act, shift[0], shift[1], fro)
        self._n, self._M = n, p.shape[0]
        self.regularisation = regularisation
        self._pupil = pupil
        self.influence, self.coupling = influence, coupling

    @property
    def n(self) -> int:
        return self._n

    @property
    def actuators(self) -> int:
        """Number of active actuators (the length of a command vector)."""
        return self._core.actuators

    @property
    def pitch(self) -> float:
        """Actuator pitch [grid pixels]."""
        return self._core.pitch

    @property
    def active(self) -> np.ndarray:
        """(n+1, n+1) boolean map of the active actuators."""
        a = np.zeros((self._n + 1) ** 2, bool)
        a[np.asarray(self._core.active)] = True
        return a.reshape(self._n + 1, self._n + 1)

    @property
    def shift(self) -> tuple:
        """The registration shift (dy, dx) [grid pixels]."""
        return (self._core.shift_y, self._core.shift_x)

    @property
    def frozen(self) -> np.ndarray:
        """Flat indices i (n+1) + j of the frozen actuators (increasing)."""
        return np.asarray(self._core.frozen, dtype=np.int64)

    def frozen_mask(self) -> np.ndarray:
        """(actuators,) boolean, True for a frozen actuator (command order)."""
        return np.isin(np.flatnonzero(self.active.ravel()), self.frozen)

    def registered(self, shift=None, frozen=None) -> "FriedDM":
        """The same mirror with another registration `shift` and/or `frozen` actuators
        (None: this one's)."""
        return FriedDM(self._n, self._pupil, influence=self.influence, coupling=self.coupling,
                       regularisation=self.regularisation, dtype=self._dtype, active=self.active,
                       shift=self.shift if shift is None else shift,
                       frozen=self.frozen if frozen is None else frozen)

    @property
    def positions(self) -> np.ndarray:
        """(actuators, 2) actuator positions (y, x) [grid pixels]."""
        return np.stack([self._core.positions_y, self._core.positions_x], axis=1)

    @property
    def pupil(self) -> np.ndarray:
        return self._pupil.copy()

    @property
    def dtype(self) -> np.dtype:
        """The dtype of commands and phases."""
        return self._dtype

    def phase(self, commands, out=None) -> np.ndarray:
        """Mirror phase on the whole (M, M) grid [rad] for `commands` (actuators,)."""
        c = real_array("commands", commands, (self.actuators,), self._dtype)
        out = np.empty((self._M, self._M), self._dtype) if out is None else \
            out_array("out", out, (self._M, self._M), self._dtype, {"commands": commands})
        self._core.phase(c, out)
        return out

    def fit(self, phase) -> np.ndarray:
        """Least-squares commands for a phase (M, M) [rad] over the pupil's pixels."""
        ph = real_array("phase", phase, (self._M, self._M), self._dtype)
        out = np.empty(self.actuators, self._dtype)
        self._core.fit(ph, out)
        return out

    def influence_matrix(self):
        """Sparse (pupil pixels x actuators) matrix H of the mirror's phase per unit
        command on the pupil's pixels (``pupil > 0``, row-major), from :meth:`phase`."""
        import scipy.sparse as sp

        on = self._pupil > 0
        c = np.zeros(self.actuators, self._dtype)
        rows, cols, vals = [], [], []
        for j in range(self.actuators):
            c[j] = 1.0
            col = self.phase(c)[on]
            c[j] = 0.0
            nz = np.flatnonzero(col)
            rows.append(nz)
            cols.append(np.full(nz.size, j))
            vals.append(col[nz].astype(np.float64))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(int(on.sum()), self.actuators))

    def laplacian_sparse(self):
        """The discrete Laplacian L on the actuator grid as a scipy CSR matrix
        (actuators x actuators): 4 on the diagonal, -1 for each active 4-neighbour
        (inactive neighbours count as 0); built by the core (``FriedDM::laplacian``)."""
        import scipy.sparse as sp

        rows, cols, vals = self._core.laplacian_triplets()
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.actuators, self.actuators))

    def laplacian(self) -> np.ndarray:
        """:meth:`laplacian_sparse` as a dense (actuators, actuators) array."""
        return self.laplacian_sparse().toarray()

    def __repr__(self) -> str:
        return f"FriedDM(n={self._n}, actuators={self.actuators}, influence={self.influence!r})"
