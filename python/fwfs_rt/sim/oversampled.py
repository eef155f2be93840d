"""NOPE on an oversampled model, in command space: a reconstructor without the
detector-sampled model's mismatch (issue 6, beyond the paper).

The detector-sampled model differs from the real optics (SPEC section 6: ~15 % on the
flat frame, up to ~34 % on the interaction matrix at 16 pixels across), and that
mismatch is what limits NOPE in closed loop: its phase must then be fitted to the mirror
under a prior. Here the model is instead the optics on an `m`-times finer pupil grid with
the same focal sampling, binned to the detector (for ``m = os`` the truth sensor's own
construction, without its noise), and the unknowns are the mirror commands themselves:

    F(c)  = B I_m(H_m c) / m^2                       B: sum over m x m blocks
    r_k   = s - F(psi_k)
    g_k   = H_m^T I_m'(H_m psi_k)^* B^T r_k / m^2 - mu (L^T L)(psi_k - c0)
    omega = ||g_k||^2 / (||B I_m'(H_m psi_k) H_m g_k / m^2||^2 + mu ||L g_k||^2)
    c_k+1 = psi_k + omega g_k,    psi_k Nesterov-extrapolated as in NOPE (alpha = 3)

H_m the mirror's influence on the fine pupil, started from the linear seed's commands c0
(the prior, weight `prior` relative to trace(H^T H)/trace(L^T L), centred on them; 0 by
default since there is no model error left to keep in check). No fit: the iterate is the
command vector. Each iteration costs one intensity, one adjoint and one derivative on
the fine grid (about 8 FFTs of (m N)^2), in Python over the core's operators: a study
tool, not the real-time path.
"""

from __future__ import annotations

import time

import numpy as np

from .._checks import integer, real_number
from ..mirror import FriedDM
from ..pupil import disc_pupil
from ..reconstructors import MVM, PCuReD, WarmRestart, laplacian_prior
from ..sensor import Sensor
from .truth import bin_frame

__all__ = ["OversampledNope"]


class OversampledNope(WarmRestart):
    """NOPE in command space on an `m`-times oversampled pyramid model (see the module
    docstring). seed: an :class:`fwfs_rt.MVM` or :class:`fwfs_rt.PCuReD` on the detector
    model; masks: the factory ``masks(N, D) -> MaskSet`` of the optics (called with the
    fine sizes); iterations per frame; prior: see above. warm_after: from that frame on,
    start from the previous frame's commands moved by the mirror's change (reported with
    :meth:`mirror_moved`), as :class:`fwfs_rt.NopeReconstructor` does. Measured in R
    band, it loses to the seeded start even here (15.7 cm: 0.46 against 0.88): the
    iterations accumulated over frames lose the regularisation of stopping early."""

    PARTS = ("seed", "nope")

    def __init__(self, seed, masks, m: int = 4, iterations: int = 10, prior: float = 0.0,
                 alpha: float = 3.0, warm_after: int | None = None):
        if not isinstance(seed, (MVM, PCuReD)):
            raise ValueError(f"seed: expected a fwfs_rt.MVM or fwfs_rt.PCuReD, got {type(seed).__name__}")
        self.seed, self.dm = seed, seed.dm
        self.m = integer("m", m, minimum=1)
        self.iterations = integer("iterations", iterations, minimum=1)
        self.prior = real_number("prior", prior, minimum=0.0)
        self.alpha = real_number("alpha", alpha, minimum=3.0)
        N, D = seed.sensor.N, self.dm.n
        fine = disc_pupil(self.m * N, self.m * D)
        self.sensor = Sensor(fine, masks(self.m * N, self.m * D), dtype="float64")
        self.fine_dm = FriedDM(D, fine, active=self.dm.active)
        self._on = fine > 0
        self._H = self.fine_dm.influence_matrix()
        self._LtL, self._mu = laplacian_prior(self.dm, float(self._H.multiply(self._H).sum()), self.prior)
        self._flux = float(self._F(np.zeros(self.dm.actuators)).sum())
        self._init_frames(warm_after)

    def mirror_moved(self, delta_commands) -> None:
        """The applied commands changed by `delta_commands`: the residual's commands move by
        minus that (the warm state is a command vector: no phase to move)."""
        if self._warm is not None:
            self._warm -= np.asarray(delta_commands, dtype=np.float64)


    def _phase(self, c):
        phi = np.zeros(self._on.shape)
        phi[self._on] = self._H @ c
        return phi

    def _F(self, c):
        return bin_frame(self.sensor.intensity(self._phase(c)), self.m) / self.m ** 2

    def reconstruct(self, frame) -> np.ndarray:
        """Mirror commands (float64, actuators) for a detector frame (N, N), background
        subtracted; scaled here to the model's flux."""
        t0 = time.perf_counter()
        c0 = self.seed.reconstruct(frame).astype(np.float64)
        t1 = time.perf_counter()
        s = np.asarray(frame, dtype=np.float64)
        total = s.sum()
        if not np.isfinite(total) or total <= 0:
            self.last_status, self.last_iterations = "non_finite_frame", 0
            return c0
        s = s * (self._flux / total)
        m2 = self.m ** 2
        warm = self._next_frame_is_warm()
        c_prev = c = (self._warm if warm else c0).copy()
        status, k = "completed", 0
        for k in range(1, self.iterations + 1):
            psi = c + (k - 1) / (k + self.alpha - 1) * (c - c_prev)
            phi = self._phase(psi)
            r = s - bin_frame(self.sensor.intensity(phi), self.m) / m2
            r_fine = np.kron(r, np.ones((self.m, self.m))) / m2           # B^T r / m^2
            g = self._H.T @ self.sensor.adjoint(phi, r_fine)[self._on]
            if self._mu:
                g -= self._mu * (self._LtL @ (psi - c0))
            h = np.zeros(self._on.shape)
            h[self._on] = self._H @ g
            Jg = bin_frame(self.sensor.derivative(phi, h), self.m) / m2
            den = float(np.sum(Jg ** 2)) + self._mu * float(g @ (self._LtL @ g))
            num = float(g @ g)
            if not (np.isfinite(num) and np.isfinite(den)):
                status, k = "non_finite_step", k - 1
                break
            if den <= 0.0:
                status, k = "zero_step", k - 1
                break
            c_prev, c = c, psi + (num / den) * g
        self.last_status, self.last_iterations = status, k
        self._warm = c.copy() if self.warm_after is not None and status == "completed" else None
        self.timings["seed"] += t1 - t0
        self.timings["nope"] += time.perf_counter() - t1
        return c

    def __repr__(self) -> str:
        return (f"OversampledNope(seed={type(self.seed).__name__}, m={self.m}, "
                f"iterations={self.iterations}, prior={self.prior:g})")
