"""NOPE seeded by a linear reconstructor, with mirror commands out ("MVM-NOPE",
"PCuReD-NOPE"; docs/spec.md sections 4 and 6).

Per frame: the seed's commands ``c0`` give the start phase ``phi0 = H c0`` (H the
mirror's influence on the model grid); `iterations` NOPE iterations from ``phi0`` on the
normalised frame give ``phi``; the commands are the fit of ``phi`` regularised by a
Laplacian prior centred on the seed's commands,

    c = argmin ||H c - phi||^2_P + mu' ||L (c - c0)||^2
      = c0 + (H^T P H + mu' L^T L + eps I)^-1 H^T P (phi - phi0),

P the pupil's pixels, ``mu' = prior trace(H^T P H) / trace(L^T L)``, eps the mirror's
own Tikhonov floor (as in :meth:`fwfs_rt.FriedDM.fit`: with an actuator at every pixel
corner the waffle mode is invisible at pixel centres, so H^T P H alone is singular),
piston removed from ``phi - phi0``.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from .._checks import integer, real_array, real_number
from ..mirror import FriedDM
from .base import Reconstructor
from .mvm import MVM
from .pcured import PCuReD

__all__ = ["NopeReconstructor", "laplacian_prior", "DEFAULT_PRIOR", "DEFAULT_ITERATIONS"]

#: The default weight of the Laplacian prior of NOPE's commands fit (relative, see above):
#: the one default of the library, the loop and the command line.
DEFAULT_PRIOR = 0.3
#: The default NOPE iterations per frame of the seeded reconstructors (K-band loops).
DEFAULT_ITERATIONS = 5


def laplacian_prior(dm: FriedDM, HtH_trace: float, prior: float):
    """``(L^T L, mu')`` of the Laplacian prior of a commands fit on `dm`: the sparse L^T L
    and its weight ``mu' = prior trace(H^T H) / trace(L^T L)``."""
    L = dm.laplacian_sparse()
    LtL = (L.T @ L).tocsc()
    return LtL, prior * HtH_trace / float(LtL.diagonal().sum())


def seed_arrays(seed) -> dict:
    """A linear seed's saved arrays, prefixed ``seed_`` to sit beside its owner's."""
    return dict({f"seed_{k}": v for k, v in seed._arrays().items()}, seed_kind=seed.FILE_KIND)


def seed_from_arrays(z: dict, sensor, dm):
    """The linear seed saved by :func:`seed_arrays`, rebuilt on `sensor` and `dm`."""
    kinds = {cls.FILE_KIND: cls for cls in (MVM, PCuReD)}
    cls = kinds.get(str(z.get("seed_kind", "")))
    if cls is None:
        raise ValueError(f"path: unknown seed {str(z.get('seed_kind', ''))!r}; expected one of {sorted(kinds)}")
    return cls._from_arrays({k[5:]: v for k, v in z.items() if k.startswith("seed_")}, sensor, dm)


def frame_and_total(rec, frame, t0: float, t1: float):
    """A seed-and-NOPE reconstruction's frame check on `rec` (two-part ``PARTS``): the frame
    as float64 and its sum, ``last_estimate`` cleared; when the sum is not finite or not
    > 0, records the refusal (``last_status`` "non_finite_frame", no iterations, the seed's
    time t1 - t0) and returns None for the sum."""
    s = np.asarray(frame, dtype=np.float64)
    total = s.sum()
    rec.last_estimate = None
    if not np.isfinite(total) or total <= 0:
        rec.last_status, rec.last_iterations = "non_finite_frame", 0
        rec.last_timings = dict(zip(rec.PARTS, (t1 - t0, 0.0)))
        return s, None
    return s, total


def record_nope_result(rec, out: np.ndarray, status: str, iterations: int, t0: float, t1: float) -> np.ndarray:
    """Records a seed-and-NOPE reconstruction's outcome on `rec` (two-part ``PARTS``: the
    seed from t0 to t1, NOPE from t1 to now): ``last_status``, ``last_iterations``,
    ``last_estimate`` (a copy of `out` when NOPE completed) and ``last_timings``; returns
    `out`."""
    rec.last_status, rec.last_iterations = status, iterations
    if status == "completed":
        rec.last_estimate = out.copy()
    rec.last_timings = dict(zip(rec.PARTS, (t1 - t0, time.perf_counter() - t1)))
    return out


def deprecated_warm_after(warm_after, owner: str):
    """The former `warm_after` argument of the iterative reconstructors: the warm restart
    is the loop's now (``closed_loop(..., warm_after=k)``); kept as a default for it."""
    if warm_after is None:
        return None
    warnings.warn(f"{owner}(warm_after=...) is deprecated: the warm restart is kept by the loop; "
                  f"pass warm_after to fwfs_rt.sim.loop.closed_loop (or LoopConfig)",
                  DeprecationWarning, stacklevel=3)
    return integer("warm_after", warm_after, minimum=1)


class NopeReconstructor(Reconstructor):
    """NOPE seeded by a linear reconstructor, commands out (see the module docstring).

    seed: an :class:`fwfs_rt.MVM` or :class:`fwfs_rt.PCuReD`; NOPE runs on its sensor
    model and mirror, or on `model` (a :class:`fwfs_rt.Sensor` on the same grid, e.g. a
    calibrated model, :mod:`fwfs_rt.calibrated`). prior: the relative weight of the fit's Laplacian prior; ``0`` is
    the plain least-squares fit. background: subtracted from frames before NOPE's flux
    normalisation (the seed sees the frame as given). Other arguments as
    :class:`fwfs_rt.Nope`. The fit's sparse system is factorised once (SuperLU).

    :meth:`reconstruct` takes an optional start phase (the loop's warm restart: the
    previous frame's :attr:`last_estimate` moved by the mirror, see
    :meth:`estimate_shift`); by default NOPE starts from the seed's phase every frame.
    When NOPE stops on a guard (non-finite step, non-finite frame) the seed's commands
    are returned unchanged and :attr:`last_status` says which guard.

    ``iterations="auto"`` (docs/spec.md section 4.9): `auto` is a
    :class:`fwfs_rt.stopping.AutoIterations` on the seed's mirror (or the dict of its
    other arguments); each ``reconstruct(frame, applied=a)`` (a: the commands on the
    mirror while the frame was taken; the loop passes them) feeds the seeing estimator
    with the pseudo-open-loop commands ``c + a``, and a renewed estimate sets the count
    and prior of the next frames from the table (0 iterations: the seed alone). Without
    `applied` the count stays.
    """

    FILE_KIND = "nope"
    PARTS = ("seed", "nope", "fit")

    def __init__(self, seed, iterations: int = DEFAULT_ITERATIONS, prior: float = DEFAULT_PRIOR,
                 alpha: float = 3.0, step="steepest", bands=None, background: float = 0.0,
                 warm_after: int | None = None, auto=None, model=None):
        if not isinstance(seed, (MVM, PCuReD)):
            raise ValueError(f"seed: expected a fwfs_rt.MVM or fwfs_rt.PCuReD, got {type(seed).__name__}")
        self.seed, self.sensor, self.dm = seed, seed.sensor, seed.dm
        if model is not None:
            from ..sensor import Sensor

            if not isinstance(model, Sensor) or model.N != seed.sensor.N:
                raise ValueError(f"model: expected a fwfs_rt.Sensor on the seed's {seed.sensor.N} x "
                                 f"{seed.sensor.N} grid (NOPE's forward model), got {type(model).__name__}")
            self.sensor = model
        self.auto = None
        if isinstance(iterations, str) and iterations == "auto":
            from ..pipeline import Pipeline

            self.auto = Pipeline._make_auto(auto, self.dm)
            iterations, prior = self.auto.choice()
        elif auto is not None:
            raise ValueError("auto: only with iterations='auto'")
        self.background = real_number("background", background, minimum=0.0)
        self.warm_after = deprecated_warm_after(warm_after, "NopeReconstructor")
        self._options = dict(alpha=alpha, step=step, bands=bands)
        self._on = self.dm.pupil > 0             # the rows of the influence matrix
        self._H = self.dm.influence_matrix()
        self._set(integer("iterations", iterations, minimum=0 if self.auto is not None else 1),
                  real_number("prior", prior, minimum=0.0))
        self.last_status, self.last_iterations, self.last_estimate = "ok", 0, None
        self.last_timings = dict.fromkeys(self.PARTS, 0.0)

    def _set(self, iterations: int, prior: float) -> None:
        """Count and prior (the fit's sparse system factorised again when the prior changes)."""
        import scipy.sparse as sp
        from scipy.sparse.linalg import factorized

        from ..nope import Nope

        self._iterations = iterations
        if iterations > 0 and (getattr(self, "nope", None) is None or self.nope.iterations != iterations):
            self.nope = Nope(self.sensor, iterations=iterations, **self._options)
        elif not hasattr(self, "nope"):
            self.nope = None
        if getattr(self, "prior", None) != prior:
            self.prior = prior
            H = self._H
            HtH = (H.T @ H).tocsc()
            LtL, mu = laplacian_prior(self.dm, float(HtH.diagonal().sum()), prior)
            eps = max(self.dm.regularisation, 1e-9) * HtH.diagonal().mean()
            self._solve = factorized((HtH + mu * LtL + eps * sp.identity(H.shape[1], format="csc")).tocsc())

    @property
    def iterations(self) -> int:
        return self._iterations

    def estimate_shift(self, delta_commands) -> np.ndarray:
        """How :attr:`last_estimate` (a phase on the model grid) moves when the applied
        commands change by `delta_commands`: by the mirror's phase of that change."""
        d = real_array("delta_commands", delta_commands, (self.dm.actuators,), self.dm.dtype)
        return self.dm.phase(d)

    def reconstruct(self, frame, start=None, applied=None) -> np.ndarray:
        """Mirror commands (float64, actuators) for a frame (N, N); `start`: NOPE's start
        phase (N, N) [rad] instead of the seed's; `applied`: the commands on the mirror
        while the frame was taken (``iterations="auto"``'s seeing estimate)."""
        if applied is not None:
            applied = real_array("applied", applied, (self.dm.actuators,), np.float64)
        t0 = time.perf_counter()
        c0 = self.seed.reconstruct(frame).astype(np.float64)
        if self._iterations == 0:
            self.last_status, self.last_iterations, self.last_estimate = "ok", 0, None
            t1 = time.perf_counter()
            self.last_timings = dict(zip(self.PARTS, (t1 - t0, 0.0, 0.0)))
            self._observe(c0, applied)
            return c0
        phi_seed = self.dm.phase(c0)
        t1 = time.perf_counter()
        f = np.asarray(frame, dtype=np.float64) - self.background
        res = self.nope.reconstruct(self.nope.normalise(f), phi0=phi_seed if start is None else start)
        self.last_status, self.last_iterations = res.status, res.iterations
        t2 = time.perf_counter()
        self.last_estimate = None
        if res.ok:
            phi = res.phase.astype(np.float64)
            self.last_estimate = phi
            delta = (phi - phi_seed)[self._on]
            delta -= delta.mean()                   # piston: not sensed, not commanded
            c0 = c0 + self._solve(self._H.T @ delta)
        t3 = time.perf_counter()
        self.last_timings = dict(zip(self.PARTS, (t1 - t0, t2 - t1, t3 - t2)))
        self._observe(c0, applied)
        return c0

    def _observe(self, commands, applied) -> None:
        if self.auto is not None and applied is not None and np.all(np.isfinite(commands)):
            choice = self.auto.observe(commands, applied)
            if choice is not None:
                self._set(*choice)

    # ---- persistence ------------------------------------------------------------------
    def _arrays(self) -> dict:
        step = self._options["step"]
        bands = self._options["bands"] or []
        out = dict(seed_arrays(self.seed), iterations=self.iterations, prior=self.prior,
                   alpha=float(self._options["alpha"]), background=self.background,
                   step="steepest" if isinstance(step, str) else float(step))
        if bands:
            out.update(band_filters=np.stack([np.asarray(f, np.float64) for f, _ in bands]),
                       band_weights=np.array([float(w) for _, w in bands]))
        return out

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "NopeReconstructor":
        seed = seed_from_arrays(z, sensor, dm)
        step = str(z["step"]) if z["step"].dtype.kind in "US" else float(z["step"])
        bands = None
        if "band_filters" in z:
            bands = [(f, float(w)) for f, w in zip(z["band_filters"], z["band_weights"])]
        return cls(seed, iterations=int(z["iterations"]), prior=float(z["prior"]), alpha=float(z["alpha"]),
                   step=step, bands=bands, background=float(z["background"]))

    def __repr__(self) -> str:
        return (f"NopeReconstructor(seed={type(self.seed).__name__}, iterations={self.iterations}, "
                f"prior={self.prior:g})")


def nope_step_rule(step, name: str = "step"):
    """A command-space NOPE's step rule: ``"steepest"``, or a fixed step (a finite number
    > 0, returned as float); ValueError naming `name` otherwise."""
    if isinstance(step, str):
        if step != "steepest":
            raise ValueError(f"{name}: expected 'steepest' or a finite number > 0, got {step!r}")
        return step
    return real_number(name, step, minimum=0.0, strict_minimum=True)
