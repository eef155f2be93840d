"""NOPE: the non-linear reconstructor for any Fourier-type sensor (paper eq. n2, docs/spec.md
section 4).

    psi_k   = phi_k + (k-1)/(k+alpha-1) (phi_k - phi_{k-1})          alpha >= 3
    r_k     = s - I(psi_k)
    g_k     = I'(psi_k)^* r_k
    omega_k = ||g_k||^2 / ||I'(psi_k) g_k||_W^2                      steepest descent
    phi_k+1 = psi_k + omega_k g_k

The iteration runs in the C++ core (``cpp/include/fwfs/nope.hpp``) on the sensor's
preallocated buffers and FFTW plans, with no allocation per call. Frames are in model
units: background subtracted and scaled so that their flux equals the model's (for phase
masks ``sum chi^2``); see :meth:`Nope.normalise`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _core
from ._checks import MAX_ITERATIONS, integer, out_array, real_array, real_number
from .sensor import Sensor

__all__ = ["Nope", "NopeResult", "radial_bands", "STATUSES"]

#: Call outcomes: ran all iterations; stopped by the discrepancy principle; zero step
#: denominator (a stationary point); non-finite step; non-finite frame (nothing done).
STATUSES = ("completed", "discrepancy", "zero_step", "non_finite_step", "non_finite_frame")


@dataclass(frozen=True)
class NopeResult:
    """Outcome of one reconstruction.

    phase: the reconstructed phase [rad], (N, N), always finite.
    residual_norms: ``||s - I(psi_k)||_W`` for each evaluated iterate [frame units].
    iterations: updates applied. status: one of :data:`STATUSES`.
    history: (iterations, N, N) iterates ``phi_1 ... phi_K`` when requested, else None.
    """

    phase: np.ndarray
    residual_norms: np.ndarray
    iterations: int
    status: str
    history: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        """True unless the frame was rejected or a guard stopped the iteration."""
        return self.status in ("completed", "discrepancy", "zero_step")


def radial_bands(N: int, D: float, cuts, weights=None) -> list[tuple[np.ndarray, float]]:
    """Bands of the phase's spatial frequency for the frequency-dependent variant.

    cuts: increasing band edges [cycles per pupil]; the bands are ``[0, cuts[0])``,
    ``[cuts[0], cuts[1])``, ..., ``[cuts[-1], inf)``. weights: one per band (default 1).
    Returns ``(filter, weight)`` pairs, filters (N, N) in centred order, summing to 1.
    """
    N = integer("N", N, minimum=2)
    D = real_number("D", D, minimum=0.0, strict_minimum=True)
    cuts = np.atleast_1d(np.asarray(cuts, dtype=np.float64))
    if cuts.ndim != 1 or cuts.size < 1 or not np.all(np.isfinite(cuts)) or np.any(cuts <= 0) \
            or np.any(np.diff(cuts) <= 0):
        raise ValueError(f"cuts: expected increasing positive band edges [cycles per pupil], got {cuts}")
    nb = cuts.size + 1
    w = np.ones(nb) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (nb,) or not np.all(np.isfinite(w)):
        raise ValueError(f"weights: expected {nb} finite numbers, one per band")
    k = (np.arange(N) - N // 2) * (D / N)            # cycles per pupil, centred order
    rho = np.hypot(k[:, None], k[None, :])
    edges = np.concatenate([[0.0], cuts, [np.inf]])
    return [(((rho >= lo) & (rho < hi)).astype(np.float64), float(wb))
            for lo, hi, wb in zip(edges[:-1], edges[1:], w)]


class Nope:
    """Non-linear Landweber iteration with Nesterov acceleration on a :class:`Sensor`.

    iterations: iteration count (the real-time default), or the cap when stopping by the
        discrepancy principle. alpha: Nesterov parameter (>= 3). step: ``"steepest"``
        (steepest-descent step omega_k) or a positive number (fixed step).
    tau, delta: stop when ``||s - I(psi_k)||_W <= tau * delta`` (tau > 1, delta the noise
        level [frame units]); both or neither.
    bands: ``(filter, weight)`` pairs (filters (N, N) in centred order over the phase's
        spatial frequencies, e.g. :func:`radial_bands`): iteration k updates band
        ``k mod len(bands)`` only, scaled by its weight.
    warm_start: start each call from the previous call's result (unless `phi0` is given).
    seed: a linear reconstructor (e.g. :class:`fwfs_rt.MVM`) whose ``phase(frame)`` starts
        every call ("MVM-NOPE"); the start is `phi0` if given, else the seed's phase,
        else the warm state, else flat. The warm state is still kept and reset as usual.
    """

    def __init__(self, sensor: Sensor, iterations: int = 10, alpha: float = 3.0,
                 step="steepest", tau: float | None = None, delta: float | None = None,
                 bands=None, warm_start: bool = False, seed=None):
        if not isinstance(sensor, Sensor):
            raise ValueError(f"sensor: expected a fwfs_rt.Sensor, got {type(sensor).__name__}")
        self._sensor = sensor
        self._iterations = integer("iterations", iterations, minimum=1, maximum=MAX_ITERATIONS)
        alpha = real_number("alpha", alpha, minimum=3.0)
        if isinstance(step, str):
            if step != "steepest":
                raise ValueError(f"step: expected 'steepest' or a positive number, got {step!r}")
            rule, fixed = "steepest", 1.0
        else:
            rule, fixed = "fixed", real_number("step", step, minimum=0.0, strict_minimum=True)
        if (tau is None) != (delta is None):
            raise ValueError("tau, delta: the discrepancy principle needs both (or neither)")
        t = 0.0 if tau is None else real_number("tau", tau, minimum=1.0, strict_minimum=True)
        d = 0.0 if delta is None else real_number("delta", delta, minimum=0.0)
        N = sensor.N
        core_bands = []
        for i, b in enumerate(bands or []):
            if not isinstance(b, (tuple, list)) or len(b) != 2:
                raise ValueError(f"bands: entry {i}: expected a (filter, weight) pair")
            f = real_array(f"bands[{i}] filter", b[0], (N, N), np.float64)
            core_bands.append((np.ascontiguousarray(np.fft.ifftshift(f)),
                               real_number(f"bands[{i}] weight", b[1])))
        if seed is not None and not callable(getattr(seed, "phase", None)):
            raise ValueError("seed: expected a linear reconstructor with a phase(frame) method")
        self._seed = seed
        self._ref_flux = None
        if sensor.backend == "taichi":
            from taichi_kernels.nope import TaichiNopeCore as cls
        else:
            cls = _core.NopeF32 if sensor.dtype == np.float32 else _core.NopeF64
        self._core = cls(sensor._core, self._iterations, alpha, rule, fixed, t, d,
                         bool(warm_start), core_bands)
        self._params = dict(iterations=self._iterations, alpha=alpha, step=step, tau=tau,
                            delta=delta, bands=len(core_bands), warm_start=bool(warm_start),
                            seed=type(seed).__name__ if seed is not None else None)

    @property
    def sensor(self) -> Sensor:
        return self._sensor

    @property
    def iterations(self) -> int:
        return self._iterations

    @property
    def parameters(self) -> dict:
        return dict(self._params)

    @property
    def has_warm_state(self) -> bool:
        return self._core.has_warm_state

    def reset(self) -> None:
        """Forget the warm-start state: the next call starts flat (or from `phi0`)."""
        self._core.reset()

    def normalise(self, frame) -> np.ndarray:
        """Scale a background-subtracted frame to the model's flux (docs/spec.md section 1): the
        flux of the flat-wavefront model frame, over the pixels with non-zero weight."""
        s = self._sensor
        f = real_array("frame", frame, (s.N, s.N), np.float64)
        w = s.pixel_weights
        if self._ref_flux is None:                          # the model's flux, computed once
            ref = s.intensity(np.zeros((s.N, s.N)))
            self._ref_flux = float((ref if w is None else ref * (w > 0)).sum())
        total = (f if w is None else f * (w > 0)).sum()
        if not total > 0:
            raise ValueError("frame: has no positive flux to normalise")
        return (f * (self._ref_flux / total)).astype(s.dtype)

    def reconstruct(self, frame, phi0=None, out=None, record: bool = False) -> NopeResult:
        """Reconstruct the phase [rad] from a frame (N, N) in model units.

        phi0: start (e.g. a linear reconstruction); default flat, or the previous result
        with `warm_start`. out: (N, N) array of the sensor's dtype for the phase.
        record: also return every iterate (for convergence studies; allocates).
        A frame with NaN/inf is not an error here: the call returns status
        ``"non_finite_frame"`` with the start phase and leaves the warm state alone.
        """
        s = self._sensor
        shape = (s.N, s.N)
        f = np.asarray(frame)
        if f.shape != shape or f.dtype.kind not in "fiu":
            raise ValueError(f"frame: expected a real array of shape {shape}, got {f.shape} {f.dtype}")
        f = np.ascontiguousarray(f, dtype=s.dtype)   # NaN allowed through: reported as a status
        if phi0 is None and self._seed is not None and np.all(np.isfinite(f)):
            phi0 = self._seed.phase(f)
        p0 = None if phi0 is None else real_array("phi0", phi0, shape, s.dtype)
        res = np.empty(shape, s.dtype) if out is None else out_array("out", out, shape, s.dtype,
                                                                      {"frame": frame, "phi0": phi0})
        hist = np.zeros((self._iterations, *shape), s.dtype) if record else None
        iters, status, norms = self._core.reconstruct(f, p0, res, hist)
        if hist is not None:
            hist = hist[:iters]
        return NopeResult(phase=res, residual_norms=np.asarray(norms), iterations=iters,
                          status=status, history=hist)

    def __repr__(self) -> str:
        p = self._params
        return (f"Nope({self._sensor!r}, iterations={p['iterations']}, alpha={p['alpha']}, "
                f"step={p['step']!r}, warm_start={p['warm_start']})")
