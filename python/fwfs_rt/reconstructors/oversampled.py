"""NOPE in command space on an oversampled model: a reconstructor without the
detector-sampled model's mismatch (beyond the paper; docs/spec.md section 4, "NOPE over any
forward model").

The detector-sampled model differs from the real optics (docs/spec.md section 6: ~15-20 % on the
flat frame, up to ~34 % on the interaction matrix at 16 pixels across), and that
mismatch is what limits NOPE in closed loop: its phase must then be fitted to the mirror
under a prior. Here the model is instead the optics on an `m`-times finer pupil grid
with the same focal sampling, binned to the detector (for ``m = os`` the truth sensor's
own construction, without its noise), and the unknowns are the mirror commands:

    F(c) = B I_m(H_m c) / m^2                       B: sum over m x m blocks

with H_m the mirror's influence on the fine pupil, started from the linear seed's
commands c0, and an optional Laplacian prior ``mu ||L (c - c0)||^2`` (weight `prior`
relative to trace(H^T H)/trace(L^T L); 0 by default since no model error is left to
keep in check). The iteration is the core's one NOPE iteration (``fwfs/nope.hpp``) on
the command-space model in its real-time form (``fwfs/fine_model.hpp``, equal to
``fwfs/command_model.hpp`` to rounding), in double precision or float32 (`dtype`); no
fit: the iterate is the command vector. Each iteration costs one intensity, one adjoint
and one derivative on the fine grid (about 6 + 3 n_c FFTs of (m N)^2): at the truth's
oversampling a study tool; at m = 2 (``--model fine2``, docs/spec.md section 4.11) about
4-6x the detector model per iteration.
"""

from __future__ import annotations

import time

import numpy as np

from .. import _core
from .._checks import MAX_ITERATIONS, integer, real_array, real_number
from ..masks import MaskSet
from ..mirror import FriedDM
from ..pupil import disc_pupil
from ..sensor import Sensor
from .base import Reconstructor
from .mvm import MVM
from .nope import (deprecated_warm_after, frame_and_total, nope_step_rule, record_nope_result, seed_arrays,
                   seed_from_arrays)
from .pcured import PCuReD

__all__ = ["OversampledNope"]


class OversampledNope(Reconstructor):
    """NOPE in command space on an `m`-times oversampled model (see the module docstring).

    seed: an :class:`fwfs_rt.MVM` or :class:`fwfs_rt.PCuReD` on the detector model;
    masks: the factory ``masks(N, D) -> MaskSet`` of the optics (called with the fine
    sizes), or a :class:`fwfs_rt.MaskSet` already on the fine grid; iterations per frame;
    prior: see above; alpha: Nesterov parameter. :meth:`reconstruct` takes an optional
    start (commands) for the loop's warm restart; measured in R band, a warm restart
    loses to the seeded start even here (15.7 cm: 0.46 against 0.88): the iterations
    accumulated over frames lose the regularisation of stopping early.
    """

    FILE_KIND = "oversampled-nope"
    PARTS = ("seed", "nope")

    def __init__(self, seed, masks, m: int = 4, iterations: int = 10, prior: float = 0.0,
                 alpha: float = 3.0, warm_after: int | None = None, dtype="float64", step="steepest"):
        if not isinstance(seed, (MVM, PCuReD)):
            raise ValueError(f"seed: expected a fwfs_rt.MVM or fwfs_rt.PCuReD, got {type(seed).__name__}")
        self.seed, self.sensor, self.dm = seed, seed.sensor, seed.dm
        self.m = integer("m", m, minimum=1)
        self.iterations = integer("iterations", iterations, minimum=1, maximum=MAX_ITERATIONS)
        self.prior = real_number("prior", prior, minimum=0.0)
        self.alpha = real_number("alpha", alpha, minimum=3.0)
        self.warm_after = deprecated_warm_after(warm_after, "OversampledNope")
        if dtype not in ("float32", "float64", np.float32, np.float64):
            raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
        self.dtype = np.dtype(dtype)
        self.step = nope_step_rule(step)
        N, D = self.sensor.N, self.dm.n
        fine = disc_pupil(self.m * N, self.m * D)
        ms = masks if isinstance(masks, MaskSet) else masks(self.m * N, self.m * D)
        if not isinstance(ms, MaskSet) or ms.N != self.m * N:
            raise ValueError(f"masks: expected a factory masks(N, D) -> MaskSet or a MaskSet on the "
                             f"{self.m * N} x {self.m * N} fine grid")
        self.fine_sensor = Sensor(fine, ms, dtype=self.dtype.name, planner=self.sensor.planner)
        self.fine_dm = FriedDM(D, fine, active=self.dm.active, dtype=self.dtype.name)
        # the real-time form of the model (fwfs/fine_model.hpp; equal to CommandModel to rounding)
        core = _core.FineNopeF32 if self.dtype == np.float32 else _core.FineNopeF64
        fixed = self.step != "steepest"
        self._core = core(self.fine_dm._core, self.fine_sensor._core, self.m, self.prior,
                          self.iterations, self.alpha, step="fixed" if fixed else "steepest",
                          fixed_step=self.step if fixed else 1.0)
        self._flux = float(self.model_frame(np.zeros(self.dm.actuators)).sum())
        self.last_status, self.last_iterations, self.last_estimate = "ok", 0, None
        self.last_timings = dict.fromkeys(self.PARTS, 0.0)

    def model_frame(self, commands) -> np.ndarray:
        """The model's noise-free detector frame ``F(c)`` (N, N) for `commands`."""
        c = real_array("commands", commands, (self.dm.actuators,), self.dtype)
        out = np.empty((self.sensor.N, self.sensor.N), dtype=self.dtype)
        self._core.frame(c, out)
        return out.astype(np.float64)

    def estimate_shift(self, delta_commands) -> np.ndarray:
        """How :attr:`last_estimate` (commands) moves when the applied commands change by
        `delta_commands`: by that change."""
        return real_array("delta_commands", delta_commands, (self.dm.actuators,), np.float64)

    def reconstruct(self, frame, start=None) -> np.ndarray:
        """Mirror commands (float64, actuators) for a detector frame (N, N), background
        subtracted (scaled here to the model's flux); `start`: NOPE's start commands
        instead of the seed's."""
        t0 = time.perf_counter()
        c0 = self.seed.reconstruct(frame).astype(np.float64)
        t1 = time.perf_counter()
        s, total = frame_and_total(self, frame, t0, t1)
        if total is None:
            return c0
        s = np.ascontiguousarray(s * (self._flux / total), dtype=self.dtype)
        self._core.set_prior_centre(c0.astype(self.dtype))
        x0 = c0 if start is None else real_array("start", start, (self.dm.actuators,), np.float64)
        out = np.empty(self.dm.actuators, dtype=self.dtype)
        iters, status, _ = self._core.reconstruct(s, np.ascontiguousarray(x0, dtype=self.dtype), out, None)
        out = out.astype(np.float64)
        return record_nope_result(self, out, status, iters, t0, t1)

    # ---- persistence ------------------------------------------------------------------
    def _arrays(self) -> dict:
        ms = self.fine_sensor.mask_set
        return dict(seed_arrays(self.seed), m=self.m, iterations=self.iterations,
                    prior=self.prior, alpha=self.alpha, dtype=self.dtype.name, fine_masks=np.stack(ms.masks),
                    fine_weights=ms.weights, fine_name=ms.name, step=0.0 if self.step == "steepest" else self.step)

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "OversampledNope":
        seed = seed_from_arrays(z, sensor, dm)
        ms = MaskSet(tuple(z["fine_masks"]), z["fine_weights"], name=str(z["fine_name"]))
        return cls(seed, ms, m=int(z["m"]), iterations=int(z["iterations"]), prior=float(z["prior"]),
                   alpha=float(z["alpha"]), dtype=str(z["dtype"]) if "dtype" in z else "float64",
                   step=float(z["step"]) if "step" in z and float(z["step"]) > 0 else "steepest")

    def __repr__(self) -> str:
        return (f"OversampledNope(seed={type(self.seed).__name__}, m={self.m}, "
                f"iterations={self.iterations}, prior={self.prior:g}, dtype={self.dtype.name!r}, "
                f"step={self.step!r})")
