"""NOPE (paper eq. n2, SPEC section 4) with Taichi kernels on a TaichiSensorCore: the
interface of fwfs_rt._core.NopeF32/F64, the same iteration, guards and statuses as
``cpp/include/fwfs/nope.hpp`` (the step and norms accumulated in double)."""

import numpy as np

from . import ops


class TaichiNopeCore:
    def __init__(self, sensor, iterations, alpha, step, fixed_step, tau, delta, warm_start, bands):
        self.s = sensor
        self.iterations, self.alpha = int(iterations), float(alpha)
        self.steepest, self.fixed_step = step == "steepest", float(fixed_step)
        self.tau, self.delta, self.warm_start = float(tau), float(delta), bool(warm_start)
        self.bands = [(np.asarray(f, np.float64), float(w)) for f, w in bands]  # FFT order
        shape, dt = sensor.chi.shape, sensor.dtype
        self.support = (sensor.chi != 0).astype(dt)
        self.warm = None
        new = lambda: np.zeros(shape, dt)  # noqa: E731
        self.model, self.r, self.g, self.dg, self.psi, self.next = new(), new(), new(), new(), new(), new()

    @property
    def has_warm_state(self) -> bool:
        return self.warm is not None

    def reset(self):
        self.warm = None

    def _band(self, k):
        f, w = self.bands[k % len(self.bands)]
        self.g[...] = np.real(np.fft.ifft2(np.fft.fft2(self.g) * (f * w))) * self.support

    def reconstruct(self, frame, phi0, out, history=None):
        s, dt = self.s, self.s.dtype
        if phi0 is not None:
            phi = np.array(phi0, dt)
        elif self.warm_start and self.warm is not None:
            phi = self.warm.copy()
        else:
            phi = np.zeros_like(frame, dt)
        prev = phi.copy()
        residuals, status, done = [], "completed", 0
        if not np.all(np.isfinite(frame)):
            out[...] = phi
            return 0, "non_finite_frame", []
        bound = self.tau * self.delta
        w = s.pixel_weights
        for k in range(self.iterations):
            ops.nesterov(phi, prev, s.scalar((k - 1.0) / (k + self.alpha - 1.0)), self.psi)
            s.set_phase(self.psi)
            s._intensity(self.model)
            residuals.append(float(np.sqrt(ops.residual(frame, self.model, w, self.r))))
            if self.tau > 0 and residuals[-1] <= bound:
                phi[...] = self.psi
                status = "discrepancy"
                break
            s._adjoint(self.r, self.g, weighted=False)   # r is already weighted
            if self.bands:
                self._band(k)
            omega = self.fixed_step
            if self.steepest:
                num = ops.weighted_norm2(self.g, np.ones_like(self.g))
                s._derivative(self.g, self.dg)
                den = ops.weighted_norm2(self.dg, w)
                if not (np.isfinite(num) and np.isfinite(den)):
                    status = "non_finite_step"
                    break
                if not den > 0:
                    status = "zero_step"
                    break
                omega = num / den
            ops.axpy(self.psi, s.scalar(omega), self.g, self.next)
            if not (np.isfinite(omega) and np.all(np.isfinite(self.next))):
                status = "non_finite_step"
                break
            prev, phi = phi, self.next.copy()
            done = k + 1
            if history is not None:
                history[k] = phi
        out[...] = phi
        self.warm = phi.copy()
        return done, status, residuals
