"""NOPE in command space on the sub-pixel phase model (``--model subpixel``, docs/spec.md
section 4.12): the optics stay on the detector grid -- every transform has the detector
model's size -- but the mirror's phase is seen at the ``m x m`` fine points of every
detector pixel, so that waffle-like mirror modes, which the detector grid sees as each
pixel's corner mean (zero), are seen as the truth sees them.

With ``u = chi_m exp(-i H_m c)`` the field on the ``mN x mN`` fine grid (``chi_m`` the
fine disc, ``H_m`` the mirror's influence there) and ``u_ab`` (``N x N``) its samples at
the fine point ``(a, b)`` of every pixel, offset ``delta_ab = ((a + 1/2)/m - 1/2,
(b + 1/2)/m - 1/2)`` pixel from the pixel's centre, the model's focal field is the fine
field's spectrum on the detector's focal grid, exactly (the first stage of a decimated
``mN`` transform, kept at the base band):

    U(k)   = m^-2 sum_ab exp(-2 pi i k . delta_ab / N) F(u_ab)(k)
    A_c    = F^-1(M_c . U),       F(c) = sum_c w_c |A_c|^2        [detector frame]

(``M_c``, ``w_c`` the detector grid's masks; the image sampled at the pixel centres).
Derivative and adjoint (``E_ab`` the adjoint field at the fine points):

    F'(c) h    = sum_c 2 w_c Re(conj(A_c) F^-1(M_c . dU)),  dU from du = -i u (H_m h)
    E_ab       = m^-2 F^-1(exp(+2 pi i k . delta_ab / N) sum_c conj(M_c) F(w_c r A_c))
    F'(c)^* r  = H_m^T (2 Im(u conj(E)))

NOPE's iteration and its Laplacian prior are those of the command-space models (section
4.8), the prior's weight ``mu = prior trace(H_m^T H_m) / trace(L^T L)`` as fine2's.
:class:`SubpixelModel` is the NumPy reference (float64); :class:`SubpixelNope` runs either
it (``dtype=None``) or the model's real-time form in the C++ core
(``fwfs/subpixel_model.hpp``, ``dtype="float32"`` or ``"float64"``: no allocation per
call, equal to the reference to rounding, tests/test_subpixel.py).
"""

from __future__ import annotations

import time

import numpy as np

from .. import _core
from .._checks import MAX_ITERATIONS, integer, real_array, real_number
from ..mirror import FriedDM
from ..pupil import disc_pupil
from .base import Reconstructor
from .mvm import MVM
from .nope import frame_and_total, nope_step_rule, record_nope_result, seed_arrays, seed_from_arrays
from .pcured import PCuReD

__all__ = ["SubpixelModel", "SubpixelNope"]


class SubpixelModel:
    """The sub-pixel phase model ``F(c)`` of the module docstring, with its derivative and
    adjoint, for the detector-grid `sensor` (its masks and weights; a disc pupil of the
    mirror's `dm.n` pixels across, centred as ``disc_pupil``) and mirror `dm`; `m`: fine
    points per pixel side (2 by default)."""

    def __init__(self, sensor, dm: FriedDM, m: int = 2):
        self.m = integer("m", m, minimum=1)
        N, D = sensor.N, dm.n
        self.N, self.dm = N, dm
        ms = sensor.mask_set
        self.masks = np.stack([np.fft.ifftshift(k) for k in ms.masks])          # FFT order
        self.weights = np.asarray(ms.weights, dtype=np.float64)
        self.chi = disc_pupil(self.m * N, self.m * D)
        self.fine_dm = FriedDM(D, self.chi, active=dm.active)
        self.H = self.fine_dm.influence_matrix().tocsr()                       # fine pupil pixels x actuators
        self.on = np.flatnonzero(self.chi.ravel() > 0)
        k = np.fft.fftfreq(N) * N
        ky, kx = np.meshgrid(k, k, indexing="ij")
        off = (np.arange(self.m) + 0.5) / self.m - 0.5
        self.ramps = np.stack([np.exp(-2j * np.pi * (ky * off[a] + kx * off[b]) / N)
                               for a in range(self.m) for b in range(self.m)])  # (m^2, N, N)
        self._at = None

    # ---- the fine grid <-> its m^2 polyphase parts ----------------------------------------
    def _split(self, fine: np.ndarray) -> np.ndarray:
        m, N = self.m, self.N
        return fine.reshape(N, m, N, m).transpose(1, 3, 0, 2).reshape(m * m, N, N)

    def _join(self, parts: np.ndarray) -> np.ndarray:
        m, N = self.m, self.N
        return parts.reshape(m, m, N, N).transpose(2, 0, 3, 1).reshape(m * N, m * N)

    def _phase(self, commands) -> np.ndarray:
        phi = np.zeros(self.chi.size)
        phi[self.on] = self.H @ commands
        return phi.reshape(self.chi.shape)

    def _spectrum(self, u_fine) -> np.ndarray:
        return (self.ramps * np.fft.fft2(self._split(u_fine))).sum(axis=0) / self.m ** 2

    # ---- the model ------------------------------------------------------------------------
    def set_point(self, commands) -> np.ndarray:
        """Evaluate at `commands`, keep what the derivative and adjoint need; the frame."""
        c = np.asarray(commands, dtype=np.float64)
        u = self.chi * np.exp(-1j * self._phase(c))
        A = np.fft.ifft2(self.masks * self._spectrum(u)[None])
        self._at = (u, A)
        return np.einsum("c,cij->ij", self.weights, np.abs(A) ** 2)

    def frame(self, commands) -> np.ndarray:
        """The model's noise-free detector frame (N, N) for `commands` (set point kept)."""
        return self.set_point(commands)

    def derivative(self, h) -> np.ndarray:
        """``F'(c) h`` at the set point (N, N)."""
        u, A = self._at
        du = -1j * u * self._phase(np.asarray(h, dtype=np.float64))
        dA = np.fft.ifft2(self.masks * self._spectrum(du)[None])
        return 2 * np.einsum("c,cij->ij", self.weights, (np.conj(A) * dA).real)

    def adjoint(self, r) -> np.ndarray:
        """``F'(c)^* r`` at the set point (actuators,) for a detector-frame residual `r`."""
        u, A = self._at
        G = self.weights[:, None, None] * np.asarray(r, dtype=np.float64)[None] * A
        V = (np.conj(self.masks) * np.fft.fft2(G)).sum(axis=0)
        E = self._join(np.fft.ifft2(np.conj(self.ramps) * V[None])) / self.m ** 2
        g = 2 * (u * np.conj(E)).imag
        return self.H.T @ g.ravel()[self.on]


class SubpixelNope(Reconstructor):
    """NOPE in command space on :class:`SubpixelModel` (module docstring): seeded by the
    linear `seed` (an :class:`fwfs_rt.MVM` or :class:`fwfs_rt.PCuReD` on the detector
    model), `iterations` steepest-descent steps with Nesterov extrapolation (`alpha`) per
    frame, the Laplacian `prior` centred on the seed's commands; `m` fine points per pixel
    side. Frames are scaled to the model's flat-frame flux. dtype: None runs the NumPy
    reference (float64); ``"float32"`` or ``"float64"`` the C++ core's real-time form.

    step: ``"steepest"`` (the steepest-descent step ``omega_k = ||g||^2 / ||F' g||^2``,
    one derivative of the model per iteration) or a positive number, a fixed step
    ``omega`` [rad^2 per frame unit^2 at the model's flux] that skips the derivative
    (fwfs::Nope's StepRule::Fixed on the core; the same update on the reference)."""

    FILE_KIND = "subpixel-nope"
    PARTS = ("seed", "nope")

    def __init__(self, seed, m: int = 2, iterations: int = 10, prior: float = 0.0, alpha: float = 3.0,
                 dtype=None, step="steepest"):
        if not isinstance(seed, (MVM, PCuReD)):
            raise ValueError(f"seed: expected a fwfs_rt.MVM or fwfs_rt.PCuReD, got {type(seed).__name__}")
        self.seed, self.sensor, self.dm = seed, seed.sensor, seed.dm
        self.iterations = integer("iterations", iterations, minimum=1, maximum=MAX_ITERATIONS)
        self.prior = real_number("prior", prior, minimum=0.0)
        self.alpha = real_number("alpha", alpha, minimum=3.0)
        if dtype not in (None, "float32", "float64", np.float32, np.float64):
            raise ValueError(f"dtype: expected None (the NumPy reference), 'float32' or 'float64', got {dtype!r}")
        self.dtype = None if dtype is None else np.dtype(dtype)
        self.step = nope_step_rule(step)
        self.model = SubpixelModel(self.sensor, self.dm, m=m)
        self.m = self.model.m
        self._core = None
        if self.dtype is not None:
            from ..sensor import Sensor

            name = self.dtype.name
            self._core_sensor = Sensor(self.sensor.pupil, self.sensor.mask_set, dtype=name, planner=self.sensor.planner)
            self._core_dm = FriedDM(self.dm.n, self.model.chi, active=self.dm.active, dtype=name)
            core = _core.SubpixelNopeF32 if self.dtype == np.float32 else _core.SubpixelNopeF64
            fixed = self.step != "steepest"
            self._core = core(self._core_dm._core, self._core_sensor._core, self.m,
                              np.ascontiguousarray(self.model.chi, dtype=self.dtype), self.prior,
                              self.iterations, self.alpha, step="fixed" if fixed else "steepest",
                              fixed_step=self.step if fixed else 1.0)
        L = self.dm.laplacian_sparse()
        self._LtL = (L.T @ L).tocsr()
        tr = float(self._LtL.diagonal().sum())
        self.mu = self.prior * float(self.model.H.multiply(self.model.H).sum()) / tr if tr > 0 else 0.0
        self._L = L
        self._flux = float(self.model.frame(np.zeros(self.dm.actuators)).sum())
        self.last_status, self.last_iterations, self.last_estimate = "ok", 0, None
        self.last_timings = dict.fromkeys(self.PARTS, 0.0)

    def model_frame(self, commands) -> np.ndarray:
        """The model's noise-free detector frame ``F(c)`` (N, N) for `commands` (float64;
        from the C++ core in its dtype when it runs)."""
        if self._core is None:
            return self.model.frame(real_array("commands", commands, (self.dm.actuators,), np.float64))
        c = real_array("commands", commands, (self.dm.actuators,), self.dtype)
        out = np.empty((self.sensor.N, self.sensor.N), dtype=self.dtype)
        self._core.frame(c, out)
        return out.astype(np.float64)

    def estimate_shift(self, delta_commands) -> np.ndarray:
        """How :attr:`last_estimate` moves when the applied commands change: by that change."""
        return real_array("delta_commands", delta_commands, (self.dm.actuators,), np.float64)

    def iterate(self, s, c0, x0) -> tuple[np.ndarray, str, int]:
        """`iterations` NOPE steps on the frame `s` (model flux) from `x0`, the prior
        centred on `c0`: (commands, status, iterations done), on the NumPy reference."""
        x_prev = x = np.array(x0, dtype=np.float64)
        for k in range(self.iterations):
            beta = (k - 1) / (k + self.alpha - 1)
            psi = x + beta * (x - x_prev)
            r = s - self.model.set_point(psi)
            g = self.model.adjoint(r)
            if self.mu > 0:
                g -= self.mu * (self._LtL @ (psi - c0))
            if self.step != "steepest":
                new = psi + self.step * g
                if not np.isfinite(new).all():
                    return x, "non_finite_step", k
                x_prev, x = x, new
                continue
            dg = self.model.derivative(g)
            den = float(np.sum(dg ** 2)) + (self.mu * float(np.sum((self._L @ g) ** 2)) if self.mu > 0 else 0.0)
            num = float(g @ g)
            if not den > 0:
                return x, "zero_step", k
            step = num / den
            new = psi + step * g
            if not (np.isfinite(step) and np.isfinite(new).all()):
                return x, "non_finite_step", k
            x_prev, x = x, new
        return x, "completed", self.iterations

    def reconstruct(self, frame, start=None) -> np.ndarray:
        """Mirror commands (float64, actuators) for a detector frame (N, N), background
        subtracted (scaled here to the model's flux); `start`: NOPE's start commands
        instead of the seed's."""
        t0 = time.perf_counter()
        c0 = np.asarray(self.seed.reconstruct(frame), dtype=np.float64)
        t1 = time.perf_counter()
        s, total = frame_and_total(self, frame, t0, t1)
        if total is None:
            return c0
        x0 = c0 if start is None else real_array("start", start, (self.dm.actuators,), np.float64)
        if self._core is None:
            out, status, iters = self.iterate(s * (self._flux / total), c0, x0)
        else:
            self._core.set_prior_centre(c0.astype(self.dtype))
            res = np.empty(self.dm.actuators, dtype=self.dtype)
            iters, status, _ = self._core.reconstruct(np.ascontiguousarray(s * (self._flux / total), dtype=self.dtype),
                                                      np.ascontiguousarray(x0, dtype=self.dtype), res, None)
            out = res.astype(np.float64)
        return record_nope_result(self, out, status, iters, t0, t1)

    # ---- persistence ------------------------------------------------------------------
    def _arrays(self) -> dict:
        return dict(seed_arrays(self.seed), m=self.m, iterations=self.iterations, prior=self.prior,
                    alpha=self.alpha, dtype="" if self.dtype is None else self.dtype.name,
                    step=0.0 if self.step == "steepest" else self.step)

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "SubpixelNope":
        return cls(seed_from_arrays(z, sensor, dm), m=int(z["m"]), iterations=int(z["iterations"]),
                   prior=float(z["prior"]), alpha=float(z["alpha"]), dtype=str(z["dtype"]) or None,
                   step=float(z["step"]) if "step" in z and float(z["step"]) > 0 else "steepest")

    def __repr__(self) -> str:
        return (f"SubpixelNope(seed={type(self.seed).__name__}, m={self.m}, iterations={self.iterations}, "
                f"prior={self.prior:g}, dtype={None if self.dtype is None else self.dtype.name!r}, "
                f"step={self.step!r})")
