"""The real-time pipeline (docs/spec.md section 8): one C++ object
(``cpp/include/fwfs/pipeline.hpp``) from a detector frame to integrated mirror commands
— preprocessing (background, flat field, bad pixels, flux), the seed (MVM or PCuReD),
k NOPE iterations on the sensor model, the regularised commands fit, the integrator
with clipping — that an RTC embeds through the C API, and that Python drives here.

    pipe = fwfs_rt.Pipeline(sensor, dm, seed="mvm", iterations=3, gain=0.3)
    res = pipe.process(frame)          # res.commands, res.status, res.microseconds
    pipe.save("pipeline.fits"); pipe = fwfs_rt.Pipeline.load("pipeline.fits")

Everything the pipeline is built from is its *calibration*: a dict (the keys of
``docs/calibration_file.md``) that :meth:`Pipeline.save` writes to a FITS file and
:meth:`Pipeline.load` reads back. The seed is calibrated on the sensor model, or given
already calibrated (an :class:`fwfs_rt.MVM` or :class:`fwfs_rt.PCuReD`, e.g. from frames
measured on the instrument).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from . import _core
from ._checks import MAX_PIPELINE_ITERATIONS, integer, real_array, real_number
from .masks import MaskSet
from .mirror import FriedDM
from .reconstructors import DEFAULT_PRIOR, MVM, PCuReD
from .sensor import Sensor

__all__ = ["Pipeline", "PipelineResult", "STAGES", "STATUSES"]

#: The stages of a frame, in the order of the per-stage times.
STAGES = tuple(_core.PIPELINE_STAGES)
#: Frame outcomes: "ok" and "seed_only" (NOPE stopped on a guard: the seed's commands)
#: wrote new commands; "lock_reset" (loss of lock detected) reset the integrator to 0; the
#: others (:data:`REFUSED`) refused the frame and kept the last commands.
STATUSES = tuple(_core.PIPELINE_STATUSES)
REFUSED = ("non_finite_frame", "no_flux", "saturated", "non_finite_result")
#: The status codes of :data:`REFUSED` (as in the telemetry).
REFUSED_CODES = tuple(STATUSES.index(s) for s in REFUSED)
_DEFAULTS = dict(_core.PIPELINE_DEFAULTS)
_SEEDS = ("mvm", "mvm-slopes", "pcured")


@dataclass(frozen=True)
class PipelineResult:
    """One frame's outcome: the commands written (the integrator's state, or the last
    commands when the frame was refused), the status, NOPE's updates and first/last
    residual norms [model units], the per-stage times [us]."""

    commands: np.ndarray
    status: str
    nope_iterations: int
    residual_norms: tuple
    microseconds: dict

    @property
    def refused(self) -> bool:
        return self.status in REFUSED


def _optional_map(name, value, N, dtype=np.float64):
    return None if value is None else real_array(name, value, (N, N), dtype)


class Pipeline:
    """The real-time chain on a sensor model and its mirror (see the module docstring).

    sensor: the model (its pupil, masks, threads; the pipeline makes its own C++ sensor
    in `dtype`). dm: a :class:`fwfs_rt.FriedDM` on the sensor's grid. seed: ``"mvm"``
    (full-frame MVM calibrated on the model with `regularisation`), ``"mvm-slopes"``,
    ``"pcured"`` (calibrated taps), or a calibrated :class:`fwfs_rt.MVM` /
    :class:`fwfs_rt.PCuReD` on this sensor and mirror. iterations: NOPE iterations per
    frame (0: the seed alone). gain, leak: the integrator
    ``u_t = (1 - leak) u_{t-1} + gain c``; clip: stroke [rad] (None: none). prior: the
    commands fit's relative Laplacian weight. background, flat: (N, N) maps [frame units]
    subtracted / divided; bad_pixels: (N, N) boolean map (weight 0 in NOPE, neutral value
    in the seed's signals); saturation: raw level of a saturated pixel (None: no check),
    max_saturated: the fraction of good pixels that may reach it. telemetry: records kept
    for :meth:`drain_telemetry`; telemetry_frames: record the frames too. lock_factor:
    loss-of-lock detection (None: off): when the reconstruction's rms stays above
    `lock_factor` (> 1) times its running level (averaged over `lock_memory` accepted
    frames, after as many) for `lock_frames` frames in a row, the integrator is reset to 0
    (status ``"lock_reset"``) and the loop closes again.

    threads: the threads one frame is split over (fwfs/pool.hpp; README "Latency"): the
    calling thread and ``threads - 1`` workers made here that spin between frames (a
    core each); the transforms' row and column passes, the pointwise passes and the
    commands fit (its products with H_P^T and the two halves of its solve) are split, the
    seed and the controller are not. pin: the workers' CPUs
    (``threads - 1`` CPU numbers; None: not pinned; the calling thread is the caller's
    to pin). The commands equal those of one thread to rounding (other FFT plans). Both
    are the machine's settings, not the calibration's: :attr:`calibration` and its file
    do not hold them.

    fit_precision: the commands fit's solve (fwfs/commands_fit.hpp): ``"auto"`` (the
    default: the pipeline's `dtype`; a float32 pipeline's fit in float32 costs no Strehl
    measurably in paired closed loops, README "The commands fit in float32"),
    ``"double"``, ``"float"`` (its factor and arithmetic in float32) or
    ``"float-refined"`` (float32 solves with one step of iterative refinement in double:
    the double solve's accuracy, but measured slower than it). A choice of the solve, like
    `threads`: not held by :attr:`calibration` or its file.

    ``iterations="auto"`` (docs/spec.md section 4.9): the count and the prior come from a
    stopping-index table and the seeing estimated from the pipeline's own data. `auto`:
    a :class:`fwfs_rt.stopping.AutoIterations` on this `dm`, or the dict of its other
    arguments (``table``, ``band``, ``photons``, ``diameter``, ``wavelength``, and
    optionally ``L0``, ``window``, ``r0``, ``memory``). Each accepted frame's reconstruction
    ``(u_t - (1 - leak) u_{t-1}) / gain`` plus the commands applied while it was taken
    (the pipeline's output `delay` frames earlier: the loop's latency in frames) is its
    pseudo-open-loop commands; when the estimate is renewed (once per window) and the
    table's choice differs from the running one, :meth:`reconfigure` hands the new count
    and prior to the loop (lock-free; retried at the next frame if the loop has not taken
    the previous calibration yet). The chain starts with the table's choice at the
    estimator's initial r0. With a `clip` the reconstruction so derived is that of the
    clipped commands. :attr:`auto` keeps the estimates and choices (``auto.history``).
    """

    def __init__(self, sensor: Sensor, dm: FriedDM, seed="mvm", iterations: int = _DEFAULTS["iterations"],
                 gain: float = _DEFAULTS["gain"], leak: float = _DEFAULTS["leak"],
                 prior: float = DEFAULT_PRIOR, regularisation: float = 1e-2, clip: float | None = None,
                 alpha: float = _DEFAULTS["alpha"], background=None, flat=None, bad_pixels=None,
                 saturation: float | None = None, max_saturated: float = _DEFAULTS["max_saturated"],
                 dtype="float32", telemetry: int = _DEFAULTS["telemetry"], telemetry_frames: bool = False,
                 lock_factor: float | None = None, lock_frames: int = _DEFAULTS["lock_frames"],
                 lock_memory: int = _DEFAULTS["lock_memory"], auto=None, delay: int = 2,
                 threads: int = _DEFAULTS["threads"], pin=None,
                 fit_precision: str = _DEFAULTS["fit_precision"]):
        if not isinstance(sensor, Sensor):
            raise ValueError(f"sensor: expected a fwfs_rt.Sensor, got {type(sensor).__name__}")
        if not isinstance(dm, FriedDM) or dm.pupil.shape != (sensor.N, sensor.N):
            raise ValueError(f"dm: expected a fwfs_rt.FriedDM on the sensor's {sensor.N} x {sensor.N} grid")
        if dtype not in ("float32", "float64"):
            raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
        N = sensor.N
        self._pool = self._pool_form(threads, pin)
        self._fit_precision = self._fit_precision_form(fit_precision)
        self.auto, self._delay = None, integer("delay", delay, minimum=1)
        if isinstance(iterations, str) and iterations == "auto":
            self.auto = self._make_auto(auto, dm)
            iterations, prior = self.auto.choice()
        elif auto is not None:
            raise ValueError("auto: only with iterations='auto'")
        if isinstance(seed, str):
            if seed not in _SEEDS:
                raise ValueError(f"seed: expected one of {_SEEDS} or a calibrated MVM or PCuReD, got {seed!r}")
            if seed == "pcured":
                seed = PCuReD(sensor, dm)
            else:
                seed = MVM(sensor, dm, regularisation=real_number("regularisation", regularisation, minimum=0.0),
                           signal="slopes" if seed == "mvm-slopes" else "full-frame")
        elif not isinstance(seed, (MVM, PCuReD)):
            raise ValueError(f"seed: expected one of {_SEEDS} or a calibrated MVM or PCuReD, got "
                             f"{type(seed).__name__}")
        if seed.sensor.N != N or seed.dm.actuators != dm.actuators:
            raise ValueError("seed: calibrated for another grid or mirror than this sensor and dm")
        bad = None
        if bad_pixels is not None:
            b = np.asarray(bad_pixels)
            if b.shape != (N, N) or b.dtype.kind not in "biu":
                raise ValueError(f"bad_pixels: expected a boolean ({N}, {N}) map, got {b.shape} {b.dtype}")
            bad = b.astype(bool)
        options = dict(
            iterations=integer("iterations", iterations, minimum=0, maximum=MAX_PIPELINE_ITERATIONS),
            alpha=real_number("alpha", alpha, minimum=3.0),
            prior=real_number("prior", prior, minimum=0.0),
            gain=real_number("gain", gain, minimum=0.0),
            leak=real_number("leak", leak, minimum=0.0, maximum=1.0),
            clip=0.0 if clip is None else real_number("clip", clip, minimum=0.0, strict_minimum=True),
            saturation=0.0 if saturation is None else real_number("saturation", saturation, minimum=0.0,
                                                                  strict_minimum=True),
            max_saturated=real_number("max_saturated", max_saturated, minimum=0.0, maximum=1.0),
            telemetry=integer("telemetry", telemetry, minimum=1),
            telemetry_frames=bool(telemetry_frames),
            lock_factor=0.0 if lock_factor is None else real_number("lock_factor", lock_factor, minimum=1.0,
                                                                    strict_minimum=True),
            lock_frames=integer("lock_frames", lock_frames, minimum=1),
            lock_memory=integer("lock_memory", lock_memory, minimum=1))
        flat = _optional_map("flat", flat, N)
        if flat is not None and not np.all(flat > 0):
            raise ValueError("flat: expected gains > 0")
        cal = dict(
            dtype=dtype, n=N, pupil=sensor.pupil.astype(np.float64), masks=sensor.mask_set,
            subapertures=dm.n, active=np.flatnonzero(dm.active.ravel()).astype(np.int64),
            influence=dm.influence, coupling=float(dm.coupling if dm.coupling is not None else _core.DEFAULT_COUPLING),
            mirror_regularisation=float(dm.regularisation),
            mirror_shift=tuple(float(v) for v in dm.shift), frozen=dm.frozen.astype(np.int64),
            background=_optional_map("background", background, N), flat=flat, bad_pixels=bad,
            options=options, fft=dict(threads=sensor.threads, planner=sensor.planner))
        cal.update(self._seed_arrays(seed, dtype))
        self._build(cal, sensor, dm, seed)

    # ---- construction ---------------------------------------------------------------------
    @staticmethod
    def _make_auto(auto, dm):
        from .stopping import AutoIterations

        if isinstance(auto, AutoIterations):
            if auto.seeing.dm is not dm:
                raise ValueError("auto: expected an AutoIterations made on this pipeline's dm")
            return auto
        if not isinstance(auto, dict):
            raise ValueError("auto: expected a fwfs_rt.stopping.AutoIterations or a dict of its arguments "
                             "(table, band, photons, diameter, wavelength[, L0, window, r0, memory]) with "
                             f"iterations='auto', got {type(auto).__name__}")
        try:
            return AutoIterations(dm=dm, **auto)
        except TypeError as e:
            raise ValueError(f"auto: {e}") from e

    @staticmethod
    def _seed_arrays(seed, dtype) -> dict:
        if isinstance(seed, PCuReD):
            # a row-global seed carries its operators packed (the calibration file's form)
            rows = seed.packed_rows() if seed.preprocessing == "row-global" else (None, None)
            return dict(seed="pcured", taps_x=np.asarray(seed.taps_x, np.float64),
                        taps_y=np.asarray(seed.taps_y, np.float64),
                        reference_x=np.asarray(seed.reference[0], dtype),
                        reference_y=np.asarray(seed.reference[1], dtype), domains=int(seed.domains),
                        row_width=int(seed.row_width) if rows[0] is not None else -1,
                        row_x=rows[0], row_y=rows[1])
        return dict(seed="mvm-slopes" if seed.signal_kind == "slopes" else "mvm",
                    R=np.ascontiguousarray(seed.R, dtype), reference=np.ascontiguousarray(seed.reference, dtype))

    #: the commands fit's solves (fwfs/commands_fit.hpp; README "The commands fit in float32")
    FIT_PRECISIONS = ("auto", "double", "float", "float-refined")

    @classmethod
    def _fit_precision_form(cls, fit_precision) -> str:
        if not isinstance(fit_precision, str) or fit_precision not in cls.FIT_PRECISIONS:
            raise ValueError(f"fit_precision: expected one of {cls.FIT_PRECISIONS}, got {fit_precision!r}")
        return fit_precision

    @property
    def fit_precision(self) -> str:
        """The commands fit's solve: 'auto', 'double', 'float' or 'float-refined'."""
        return self._fit_precision

    @staticmethod
    def _pool_form(threads, pin) -> dict:
        t = integer("threads", threads, minimum=1, maximum=_core.MAX_POOL_THREADS)
        if pin is None:
            return dict(threads=t, pin=[])
        if isinstance(pin, (str, bytes)) or not hasattr(pin, "__len__"):
            raise ValueError(f"pin: expected threads - 1 = {t - 1} CPU numbers or None, got {pin!r}")
        cpus = [integer("pin", c, minimum=0) for c in pin]
        if len(cpus) != t - 1:
            raise ValueError(f"pin: expected threads - 1 = {t - 1} CPU numbers (one per worker) or None, "
                             f"got {len(cpus)}")
        return dict(threads=t, pin=cpus)

    def _build(self, cal: dict, sensor, dm, seed) -> None:
        self._cal = cal
        self.sensor, self.dm, self.seed = sensor, dm, seed
        self._dtype = np.dtype(cal["dtype"])
        cls = _core.PipelineF32 if self._dtype == np.float32 else _core.PipelineF64
        self._pool = getattr(self, "_pool", None) or self._pool_form(1, None)
        self._fit_precision = getattr(self, "_fit_precision", None) or _DEFAULTS["fit_precision"]
        self._core = cls(dict(self._core_form(cal), pool=self._pool, fit_precision=self._fit_precision))
        self.auto = getattr(self, "auto", None)
        self._delay = getattr(self, "_delay", 2)
        self._history = [np.zeros(self._core.actuators) for _ in range(self._delay)]
        self._wanted = None
        self.last_status, self.last_iterations = "ok", 0
        self.last_timings = dict.fromkeys(STAGES[:-1], 0.0)

    @staticmethod
    def _core_form(cal: dict) -> dict:
        """The calibration as the C++ binding takes it (masks in FFT order)."""
        ms: MaskSet = cal["masks"]
        core = dict(cal)
        core.update(masks=ms.fft_order(), weights=[float(w) for w in ms.weights], mask_name=ms.name,
                    images=[] if ms.images is None else [tuple(map(float, o)) for o in ms.images],
                    slope_x=[] if ms.slope_x is None else [float(v) for v in ms.slope_x],
                    slope_y=[] if ms.slope_y is None else [float(v) for v in ms.slope_y],
                    active=[int(a) for a in cal["active"]],
                    mirror_shift=tuple(float(v) for v in cal.get("mirror_shift", (0.0, 0.0))),
                    frozen=[int(a) for a in cal.get("frozen", ())],
                    bad_pixels=None if cal["bad_pixels"] is None else cal["bad_pixels"].astype(np.uint8))
        for key in ("taps_x", "taps_y"):
            if key in core:
                core[key] = [float(v) for v in core[key]]
        return core

    @classmethod
    def from_calibration(cls, cal: dict, threads: int = 1, pin=None,
                         fit_precision: str = _DEFAULTS["fit_precision"]) -> "Pipeline":
        """A pipeline from a calibration dict (as :attr:`calibration` or
        :func:`fwfs_rt.calibration_file.read_calibration` return); `threads`, `pin`,
        `fit_precision` as the constructor's."""
        cal = dict(cal)
        N = integer("n", cal["n"], minimum=2)
        sensor = Sensor(cal["pupil"], cal["masks"], dtype=cal["dtype"], threads=cal["fft"]["threads"],
                        planner=cal["fft"]["planner"])
        active = np.zeros((cal["subapertures"] + 1) ** 2, bool)
        active[np.asarray(cal["active"], np.int64)] = True
        dm = FriedDM(cal["subapertures"], cal["pupil"], influence=cal["influence"],
                     coupling=cal["coupling"] if cal["influence"] == "gaussian" else None,
                     regularisation=cal["mirror_regularisation"],
                     active=active.reshape(cal["subapertures"] + 1, -1),
                     shift=tuple(cal.get("mirror_shift", (0.0, 0.0))), frozen=cal.get("frozen"))
        if sensor.N != N:
            raise ValueError(f"pupil: expected ({N}, {N}), got {sensor.pupil.shape}")
        self = cls.__new__(cls)
        self._pool = cls._pool_form(threads, pin)
        self._fit_precision = cls._fit_precision_form(fit_precision)
        self._build(cal, sensor, dm, None)
        return self

    # ---- properties -----------------------------------------------------------------------
    @property
    def calibration(self) -> dict:
        """Everything the pipeline is built from (a deep copy)."""
        return copy.deepcopy(self._cal)

    @property
    def N(self) -> int:
        return self._cal["n"]

    @property
    def threads(self) -> int:
        """The threads a frame is split over (the constructor's `threads`)."""
        return self._core.threads

    @property
    def pin(self) -> list:
        """The workers' CPUs (empty: not pinned)."""
        return list(self._pool["pin"])

    @property
    def actuators(self) -> int:
        return self._core.actuators

    @property
    def dtype(self) -> np.dtype:
        return self._dtype

    @property
    def iterations(self) -> int:
        return self._cal["options"]["iterations"]

    @property
    def prior(self) -> float:
        return self._cal["options"]["prior"]

    @property
    def commands(self) -> np.ndarray:
        """The last commands written (a copy)."""
        return self._core.commands

    @property
    def fft_may_allocate(self) -> bool:
        return self._core.fft_may_allocate

    def controller(self) -> dict:
        """The integrator's gain and leak and the clip [rad] (0: none) now in use."""
        return {"gain": self._core.gain, "leak": self._core.leak, "clip": self._core.clip}

    def set_controller(self, gain: float | None = None, leak: float | None = None,
                       clip: float | None = None) -> None:
        """New integrator parameters, taken at the next frame (any thread)."""
        now = self.controller()
        g = now["gain"] if gain is None else real_number("gain", gain, minimum=0.0)
        lk = now["leak"] if leak is None else real_number("leak", leak, minimum=0.0, maximum=1.0)
        c = now["clip"] if clip is None else real_number("clip", clip, minimum=0.0)
        self._core.set_controller(g, lk, c)
        self._cal["options"].update(gain=g, leak=lk, clip=c)

    # ---- the real-time call ---------------------------------------------------------------
    def _frame(self, frame) -> np.ndarray:
        f = np.asarray(frame)
        if f.shape != (self.N, self.N) or f.dtype.kind not in "fiu":
            raise ValueError(f"frame: expected a real array of shape ({self.N}, {self.N}), got "
                             f"{f.shape} {f.dtype}")
        return np.ascontiguousarray(f, self._dtype)      # NaN passes: reported as a status

    def process(self, frame, out=None) -> PipelineResult:
        """One frame (N, N) in, a :class:`PipelineResult` out; out: an optional
        (actuators,) array of the pipeline's dtype for the commands."""
        f = self._frame(frame)
        if out is None:
            out = np.empty(self.actuators, self._dtype)
        elif not (isinstance(out, np.ndarray) and out.shape == (self.actuators,) and out.dtype == self._dtype
                  and out.flags.c_contiguous and out.flags.writeable):
            raise ValueError(f"out: expected a writable ({self.actuators},) {self._dtype} array")
        elif isinstance(frame, np.ndarray) and np.may_share_memory(out, frame):
            raise ValueError("out: shares memory with frame; expected an output array separate from the "
                             "inputs (out aliases frame)")
        before = self._core.commands if self.auto is not None else None
        status = self._core.process(f, out)
        if self.auto is not None:
            self._observe(status, before, out)
        rec = self._core.last_record()
        us = {k: v / 1e3 for k, v in rec["ns"].items()}
        self.last_status, self.last_iterations = status, rec["nope_iterations"]
        self.last_timings = {k: us[k] / 1e6 for k in STAGES[:-1]}
        return PipelineResult(commands=out, status=status, nope_iterations=rec["nope_iterations"],
                              residual_norms=(rec["residual_first"], rec["residual_last"]), microseconds=us)

    def _observe(self, status, before, out) -> None:
        """iterations="auto": feed the seeing estimator, reconfigure on a new choice."""
        c = self.controller()
        applied = self._history[0]
        if status in ("ok", "seed_only") and c["gain"] > 0:
            r = (out.astype(np.float64) - (1 - c["leak"]) * before.astype(np.float64)) / c["gain"]
            choice = self.auto.observe(r, applied)
            if choice is not None and choice != (self.iterations, self.prior):
                self._wanted = choice
        self._history = self._history[1:] + [out.astype(np.float64)]
        if self._wanted is not None and self.reconfigure(iterations=self._wanted[0], prior=self._wanted[1]):
            self._wanted = None

    def reset(self) -> None:
        """Zero the integrator (the loop closes afresh); with iterations="auto" the
        applied-commands history too (the seeing estimate is kept)."""
        self._core.reset()
        self._history = [np.zeros(self._core.actuators) for _ in range(self._delay)]

    def set_commands(self, commands) -> None:
        """Set the integrator's state (the commands the next frame integrates on) to
        `commands` ((actuators,) finite values; call between frames on the loop's thread,
        e.g. after a recalibration: the state projected on what the new one senses)."""
        c = real_array("commands", commands, (self.actuators,), self._dtype)
        self._core.set_commands(np.ascontiguousarray(c, self._dtype))

    def time_calls(self, frame, calls: int) -> np.ndarray:
        """Per-call wall times [ns] (int64) of ``process(frame)``, timed in C++; the
        integrator runs through them and is reset afterwards."""
        ns = self._core.time_calls(self._frame(frame), integer("calls", calls, minimum=1))
        self._core.reset()
        return ns

    def drain_telemetry(self, most: int | None = None) -> dict:
        """The telemetry records waiting (at most `most`), oldest first: arrays ``frame``,
        ``status`` (codes into :data:`STATUSES`), ``nope_iterations``, ``residual_first``,
        ``residual_last``, ``ns`` (records x stages, :data:`STAGES` order), ``commands``
        and ``frames`` (empty unless recorded); plus ``dropped``, the records lost so far
        because the ring was full."""
        out = self._core.drain_telemetry(-1 if most is None else integer("most", most, minimum=0))
        out["frames"] = out["frames"].reshape(-1, self.N, self.N)
        out["dropped"] = self._core.telemetry_dropped
        return out

    # ---- reconfiguration ------------------------------------------------------------------
    #: reconfigure()'s options and their ranges (those of the constructor and of the C++
    #: pipeline, fwfs::PipelineStages::validated): (kind, minimum, maximum, what)
    _RECONFIGURABLE = {
        "iterations": (int, 0, MAX_PIPELINE_ITERATIONS, f"an integer in [0, {MAX_PIPELINE_ITERATIONS}]"),
        "alpha": (float, 3.0, None, "a real number >= 3"),
        "prior": (float, 0.0, None, "a real number >= 0"),
        "saturation": (float, 0.0, None, "a level >= 0 (0: no check)"),
        "max_saturated": (float, 0.0, 1.0, "a fraction in [0, 1]"),
        "lock_factor": (float, 0.0, None, "0 (off) or a factor > 1"),
        "lock_frames": (int, 1, None, "an integer >= 1"),
        "lock_memory": (int, 1, None, "an integer >= 1"),
    }

    def reconfigure(self, seed=None, bad_pixels=None, mirror=None, **options) -> bool:
        """Build a new calibration — another calibrated `seed`, a new `bad_pixels` map
        ((N, N) boolean), a new `mirror` registration (a :class:`fwfs_rt.FriedDM` with
        this one's actuators and another ``shift`` and/or ``frozen`` actuators, e.g.
        ``pipe.dm.registered(shift=(0, 0.5), frozen=[...])``) and/or new `options`
        (iterations, alpha, prior, saturation, max_saturated, lock_factor, lock_frames,
        lock_memory; each checked against its range, ValueError naming it) — and hand it
        to the loop, which takes it at its next frame without waiting; the old one is
        freed on the next call here (or by :meth:`collect`). Returns False when the loop
        has not taken the previous one yet."""
        checked = {}
        for k, v in options.items():
            if k not in self._RECONFIGURABLE:
                raise ValueError(f"{k}: not an option of reconfigure(); expected one of "
                                 f"{tuple(self._RECONFIGURABLE)}")
            kind, lo, hi, what = self._RECONFIGURABLE[k]
            try:
                x = integer(k, v, minimum=lo, maximum=hi) if kind is int else \
                    real_number(k, v, minimum=lo, maximum=hi)
            except ValueError:
                raise ValueError(f"{k}: expected {what}, got {v!r}") from None
            if k == "lock_factor" and 0 < x <= 1:
                raise ValueError(f"{k}: expected {what}, got {v!r}")
            checked[k] = x
        if mirror is not None:
            if not isinstance(mirror, FriedDM) or mirror.actuators != self.actuators or \
                    mirror.n != self.dm.n or mirror.pupil.shape != (self.N, self.N) or \
                    not np.array_equal(mirror.active, self.dm.active):
                raise ValueError("mirror: expected a fwfs_rt.FriedDM with this pipeline's grid and active "
                                 "actuators (e.g. pipe.dm.registered(shift=..., frozen=...))")
        if self._core.pending:
            return False
        self._core.collect()
        cal = copy.deepcopy(self._cal)
        if bad_pixels is not None:
            b = np.asarray(bad_pixels)
            if b.shape != (self.N, self.N) or b.dtype.kind not in "biu":
                raise ValueError(f"bad_pixels: expected a boolean ({self.N}, {self.N}) map, got {b.shape} {b.dtype}")
            cal["bad_pixels"] = b.astype(bool)
        cal["options"].update(checked)
        if mirror is not None:
            cal.update(mirror_shift=tuple(float(v) for v in mirror.shift), frozen=mirror.frozen.astype(np.int64))
        if seed is not None:
            cal = {k: v for k, v in cal.items() if k not in ("R", "reference", "taps_x", "taps_y",
                                                              "reference_x", "reference_y", "domains")}
            cal.update(self._seed_arrays(seed, cal["dtype"]))
        if not self._core.offer(dict(self._core_form(cal), pool=self._pool, fit_precision=self._fit_precision)):
            raise ValueError("seed: the new calibration's frame size or actuator count differs")
        self._cal, self.seed = cal, seed if seed is not None else self.seed
        if mirror is not None:
            self.dm = mirror
        return True

    def collect(self) -> int:
        """Free the calibration the loop retired (0 or 1)."""
        return self._core.collect()

    # ---- persistence ----------------------------------------------------------------------
    def save(self, path, overwrite: bool = False) -> None:
        """Write the calibration to a FITS file (``docs/calibration_file.md``)."""
        from .calibration_file import write_calibration

        write_calibration(path, self._cal, overwrite=overwrite)

    @classmethod
    def load(cls, path) -> "Pipeline":
        """A pipeline from a calibration file written by :meth:`save` (or the C++
        ``fwfs::save_calibration``). A file the reader accepts but a pipeline cannot be
        built from (e.g. MIRREG = 0: the mirror fit's normal matrix is singular) is
        refused with a ValueError naming the file, as the C API's loader does."""
        import os

        from .calibration_file import read_calibration

        cal = read_calibration(path)
        try:
            return cls.from_calibration(cal)
        except (ValueError, RuntimeError) as e:
            raise ValueError(f"calibration file {os.fspath(path)!r}: {e}") from None

    def __repr__(self) -> str:
        seed = self._cal["seed"]
        return (f"Pipeline(seed={seed!r}, iterations={self.iterations}, actuators={self.actuators}, "
                f"dtype={self._dtype.name})")
