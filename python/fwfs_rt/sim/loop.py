"""The closed AO loop (docs/spec.md section 6): frozen-flow atmosphere, the truth sensor on a finer
grid, a reconstructor on the detector-sampled model, a Fried mirror, an integrator with a
2-frame delay at 1 kHz, and the science metrics.

Units: the mirror and the atmosphere are kept as optical path [m], so that sensing and
science wavelengths differ freely: the residual phase at a wavelength lambda is
``2 pi / lambda (opd_atmosphere - opd_mirror)``. A reconstructor returns commands in
[rad at the sensing wavelength] (the phase of the detector-sampled mirror); they become
path by ``lambda_s / (2 pi)`` and drive the same Fried geometry on the fine grid.

Control law (integrator, gain g, leak l, delay of 2 frames):
``c_{t+1} = (1 - l) c_t + g r_t`` with ``r_t`` the reconstruction of frame t, applied to
the mirror two frames later. Science: short-exposure PSFs ``|F(chi e^{i phi})|^2`` of the
residual at the science wavelength (the pupil's bounding box zero-padded to at least
twice its size: Nyquist sampling), summed after a settling period; long-exposure Strehl =
peak of the mean PSF / peak of the diffraction-limited one, beside the Marechal estimate
``exp(-sigma^2)`` of the mean residual variance.

:class:`LoopSystem` holds what does not depend on the atmosphere or the seed (the
detector model, the mirrors, the truth optics with its FFTW plans, the calibrated
reconstructors), so that many loops (:mod:`fwfs_rt.sim.e2e`) share one calibration.
:class:`LoopConfig` is the one table of a loop's parameters and their defaults (used by
:func:`closed_loop`, ``fwfs-rt loop`` and the experiment); :class:`WarmRestart` is the
loop's bookkeeping of the paper's warm restart.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import tempfile
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .. import masks as masks_mod
from .._checks import integer, real_number
from .._extras import progress_bar
from ..metrics import piston_free
from ..mirror import FriedDM
from ..pupil import disc_pupil
from ..reconstructors import DEFAULT_ITERATIONS, DEFAULT_PRIOR, MVM, SIGNALS, NopeReconstructor, PCuReD
from ..sensor import Sensor
from .atmosphere import FrozenFlowAtmosphere, Layer
from .truth import TruthSensor

__all__ = ["BANDS", "RECONSTRUCTORS", "CALIBRATIONS", "MODELS", "PAPER_RECONSTRUCTORS", "DEFAULT_LAYERS", "Telescope", "LoopConfig",
           "LoopSystem", "LoopResult", "WarmRestart", "closed_loop", "fft_size"]

#: Sensing bands [m].
BANDS = {"K": 2.2e-6, "R": 0.7e-6}
#: The reconstructors a loop can run: the paper's four (sec. 4.2), and NOPE in command
#: space on the oversampled model (:class:`fwfs_rt.reconstructors.OversampledNope`,
#: seeded by the MVM; beyond the paper), and the MVM with modal optical-gain
#: compensation by probes (:class:`fwfs_rt.reconstructors.OGMVM`), and PCuReD with the
#: row-global preprocessing for the unmodulated pyramid (``"pcured-rg"``, docs/spec.md
#: 9.2: its operators fitted on the instrument's push-pull frames, or the model's).
RECONSTRUCTORS = ("mvm", "pcured", "pcured+nope", "mvm+nope", "mvm+nope-fine", "mvm-og", "pcured-rg")
PAPER_RECONSTRUCTORS = RECONSTRUCTORS[:4]
#: Where the linear reconstructors' interaction matrices and references come from:
#: push-pull frames of the truth sensor through the loop's mirror, as real systems
#: calibrate ("instrument"), or the detector-sampled model ("model").
CALIBRATIONS = ("instrument", "model")
#: NOPE's forward model: the detector-sampled model ("detector"), the real-time model
#: fitted to instrument frames (:mod:`fwfs_rt.calibrated`, "calibrated"), or the
#: truth's own oversampled optics in command space ("fine": OversampledNope, a study
#: tool at ~300x the cost), or the optics in command space on a grid only FINE2_M = 2
#: times the detector's ("fine2": the mirror's phase on a 2x grid, float32; docs/spec.md
#: section 4.11), or the sub-pixel phase model ("subpixel": the mirror's phase at the 2 x 2
#: fine points of each pixel, the optics on the detector grid; docs/spec.md section 4.12).
MODELS = ("detector", "calibrated", "fine", "fine2", "subpixel")
FINE2_M = 2
SUBPIXEL_M = 2
#: The subpixel model in the loop: the C++ core's real-time form in float64, which
#: reproduces the loops of docs/results/e2e_subpixel_R (run on the NumPy float64 reference,
#: None) to 1e-5 in Strehl; "float32" is the form the bench times, whose loops differ by
#: up to ~0.01 on the tuning seed (README, "The sub-pixel phase model").
SUBPIXEL_DTYPE = "float64"
#: The models whose NOPE may take a fixed step (``LoopConfig(nope_step=...)``): the
#: command-space ones (OversampledNope, SubpixelNope); the pipeline's runs steepest descent.
NOPE_STEP_MODELS = ("fine", "fine2", "subpixel")
#: Three frozen-flow layers (fraction of r0^(-5/3), speed [m/s], direction [deg]): a
#: ground layer carrying most of the turbulence and two faster ones aloft.
DEFAULT_LAYERS = (Layer(0.6, 8.0, 0.0), Layer(0.25, 12.0, 60.0), Layer(0.15, 18.0, 135.0))


@dataclass(frozen=True)
class LoopConfig:
    """Every parameter of one closed loop, with the one set of defaults: ``closed_loop``
    takes a config and/or any of these fields as keywords, ``fwfs-rt loop`` takes them as
    options, and the experiment's runs are configs."""

    r0: float = 0.15                  # Fried parameter at 500 nm [m]
    L0: float = 25.0                  # outer scale [m]
    layers: tuple = DEFAULT_LAYERS    # frozen-flow layers (fraction, speed [m/s], direction [deg]); None: these
    sensing: float = 2.2e-6           # sensing wavelength [m] (K band; R: 0.7e-6)
    science: float = 2.2e-6           # science wavelength of the Strehl [m]
    gain: float = 0.3                 # integrator gain
    leak: float = 0.0                 # integrator leak, in [0, 1]
    steps: int = 200                  # time steps [frames at 1 kHz]
    settle: int = 50                  # steps before the long exposure starts
    photons: float | None = 1e4       # photons per pupil pixel and frame (None: noise-free)
    read_noise: float = 1.0           # [electrons rms per pixel]
    background: float = 0.000321      # [photons per pixel and frame]
    regularisation: float = 1e-2      # the MVM's relative Laplacian regularisation
    calibration: str = "instrument"   # the MVM's and PCuReD's calibration: "instrument" or "model"
    model: str = "detector"           # NOPE's forward model: "detector", "calibrated", "fine", "fine2" or "subpixel"
    og_amplitude: float = 0.05        # mvm-og: each probe's peak, pupil rms [rad at the sensing wavelength]
    og_window: int = 100              # mvm-og: frames per optical-gain estimate (the update period)
    iterations: int = DEFAULT_ITERATIONS   # NOPE iterations per frame
    prior: float = DEFAULT_PRIOR      # relative weight of NOPE's commands-fit prior
    nope_step: float | None = None    # command-space NOPE (NOPE_STEP_MODELS): a fixed step (None: steepest descent)
    warm_after: int | None = None     # NOPE: warm restart from this frame on (None: never)
    saturation: float | None = None   # pipeline: a pixel's saturated reading [model units] (None: no check)
    max_saturated: float = 0.0        # pipeline: the fraction of pixels that may be saturated
    lock_factor: float | None = None  # pipeline: loss-of-lock detection (None: off)
    faults: tuple = ()                # faults injected (fwfs_rt.sim.faults.Fault)
    supervise: bool = False           # pipeline: a supervisor flags stuck pixels, recalibrates when degraded
    known_faults: bool = False        # pipeline: recalibrated, re-registered, stuck actuators frozen, before the first frame
    seed: int = 0                     # seeds the atmosphere, the detector noise and the faults

    def __post_init__(self):
        real_number("r0", self.r0, minimum=0.0, strict_minimum=True)
        real_number("L0", self.L0, minimum=0.0, strict_minimum=True)
        if self.layers is None:
            object.__setattr__(self, "layers", DEFAULT_LAYERS)
        if not self.layers or not all(isinstance(la, Layer) for la in self.layers):
            raise ValueError("layers: expected a non-empty sequence of fwfs_rt.sim.atmosphere.Layer")
        object.__setattr__(self, "layers", tuple(self.layers))
        real_number("sensing", self.sensing, minimum=0.0, strict_minimum=True)
        real_number("science", self.science, minimum=0.0, strict_minimum=True)
        real_number("gain", self.gain, minimum=0.0)
        real_number("leak", self.leak, minimum=0.0, maximum=1.0)
        integer("steps", self.steps, minimum=1)
        integer("settle", self.settle, minimum=0, maximum=self.steps - 1)
        if self.photons is not None:
            real_number("photons", self.photons, minimum=0.0, strict_minimum=True)
        real_number("read_noise", self.read_noise, minimum=0.0)
        real_number("background", self.background, minimum=0.0)
        real_number("regularisation", self.regularisation, minimum=0.0)
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration: expected one of {CALIBRATIONS}, got {self.calibration!r}")
        if self.model not in MODELS:
            raise ValueError(f"model: expected one of {MODELS}, got {self.model!r}")
        real_number("og_amplitude", self.og_amplitude, minimum=0.0)
        integer("og_window", self.og_window, minimum=4)
        integer("iterations", self.iterations, minimum=1)
        real_number("prior", self.prior, minimum=0.0)
        if self.nope_step is not None:
            real_number("nope_step", self.nope_step, minimum=0.0, strict_minimum=True)
            if self.model not in NOPE_STEP_MODELS:
                raise ValueError(f"nope_step: a fixed step needs a command-space model {NOPE_STEP_MODELS}, "
                                 f"got model={self.model!r}")
        if self.warm_after is not None:
            integer("warm_after", self.warm_after, minimum=1)
        if self.saturation is not None:
            real_number("saturation", self.saturation, minimum=0.0, strict_minimum=True)
        real_number("max_saturated", self.max_saturated, minimum=0.0, maximum=1.0)
        if self.lock_factor is not None:
            real_number("lock_factor", self.lock_factor, minimum=1.0, strict_minimum=True)
        from .faults import Fault

        if not all(isinstance(f, Fault) for f in self.faults):
            raise ValueError("faults: expected a sequence of fwfs_rt.sim.faults.Fault")
        object.__setattr__(self, "faults", tuple(self.faults))
        integer("seed", self.seed, minimum=0)

    @classmethod
    def fields(cls) -> tuple:
        return tuple(f.name for f in fields(cls))

    def replace(self, **changes) -> "LoopConfig":
        """A copy with `changes`; ValueError naming an unknown parameter."""
        unknown = sorted(set(changes) - set(self.fields()))
        if unknown:
            raise ValueError(f"{unknown[0]}: not a loop parameter; expected one of {self.fields()}")
        return replace(self, **changes)


def fft_size(n: int) -> int:
    """The smallest integer >= n whose only prime factors are 2, 3, 5 and 7 (FFT-friendly
    sizes: docs/spec.md section 7 measured a 740^2 FFT at ~10 ms, a 768^2 one at a fraction)."""
    m = max(1, int(n))
    while True:
        k = m
        for p in (2, 3, 5, 7):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


@dataclass(frozen=True)
class Telescope:
    """The telescope and its sampling: `diameter` [m], `subapertures` across (= detector
    pupil pixels, = mirror subapertures: a (n+1) x (n+1) Fried mirror), truth
    oversampling `os`, detector grid `grid` (default: the FFT-friendly size >= 2 n that
    separates the four pupil images)."""

    diameter: float = 8.0
    subapertures: int = 16
    os: int = 8
    grid: int | None = None

    def __post_init__(self):
        real_number("diameter", self.diameter, minimum=0.0, strict_minimum=True)
        n = integer("subapertures", self.subapertures, minimum=4)
        integer("os", self.os, minimum=1)
        if self.grid is not None:
            integer("grid", self.grid, minimum=2 * n)

    @property
    def N(self) -> int:
        return self.grid if self.grid is not None else fft_size(2 * self.subapertures)

    @property
    def pitch(self) -> float:
        """Subaperture pitch [m]."""
        return self.diameter / self.subapertures

    @classmethod
    def elt(cls) -> "Telescope":
        """The paper's scale: 37 m, 74 x 74 sensing pixels, 75 x 75 mirror; detector grid
        160 and truth oversampling 5 (an 800^2 fine grid: FFT-friendly)."""
        return cls(diameter=37.0, subapertures=74, os=5, grid=160)


def _pyramid(N: int, D: float):
    return masks_mod.pyramid(N, N // 4)


def _from_catalogue(name: str):
    def masks(N: int, D: float):
        return masks_mod.catalogue(N, D)[name]
    return masks


class LoopSystem:
    """The parts of a loop that outlive one run: the sensor's detector-sampled model with
    its Fried mirror (the reconstructors' side), the truth sensor and the same mirror on
    the fine grid (the simulator's side), and the calibrated reconstructors, made on
    first use and cached.

    sensor: a catalogue name (:func:`fwfs_rt.masks.catalogue`, built for each grid with
    its default parameters); default the 4-sided unmodulated pyramid of the paper.
    PCuReD needs a sensor with separated pupil images; the MVM and NOPE take any.
    mvm_signal: the MVM's signal, ``"full-frame"`` or ``"slopes"`` (pupils-only slopes,
    separated-image sensors: a third of the full-frame matrix at the ELT scale). planner:
    the FFTW planning of every sensor of the system (the model, the truth, the pipelines
    and the fine model built from them); the default ``"estimate"`` fixes the plans by the
    sizes alone, so that a loop is the same bit for bit in every process and a sweep's
    results do not depend on where its loops ran (``"measure"`` plans are chosen by
    timing, and two plans may round differently). cache: a folder where the MVMs'
    calibration (interaction matrix, reference, each regularisation's inverse) is stored
    on first use and loaded by every system of the same configuration
    (:meth:`calibration_key`), e.g. the worker processes of a sweep; None: calibrated
    in this process (the same bits either way)."""

    def __init__(self, telescope: Telescope | None = None, sensor: str = "pyramid",
                 mvm_signal: str = "full-frame", threads: int = 1, planner: str = "estimate",
                 cache=None):
        self.telescope = tel = telescope or Telescope()
        self.planner = planner
        self.cache = None if cache is None else pathlib.Path(cache)
        n, N, os = tel.subapertures, tel.N, tel.os
        names = sorted(masks_mod.catalogue(N, n))
        if sensor not in names:
            raise ValueError(f"sensor: expected a catalogue name from {names} (for N = {N}, "
                             f"D = {n}), got {sensor!r}")
        self.sensor_name = sensor
        if mvm_signal not in SIGNALS:
            raise ValueError(f"mvm_signal: expected one of {SIGNALS}, got {mvm_signal!r}")
        self.mvm_signal = mvm_signal
        self.masks = _pyramid if sensor == "pyramid" else _from_catalogue(sensor)
        pupil = disc_pupil(N, n)
        self.model = Sensor(pupil, self.masks(N, n), dtype="float64", threads=threads, planner=planner)
        self.dm = FriedDM(n, pupil)
        self.truth = TruthSensor(self.masks, N, n, os=os, threads=threads, planner=planner)
        self.fine_pupil = self.truth.fine_pupil
        self.dm_fine = FriedDM(n, self.fine_pupil, active=self.dm.active)   # the same actuators
        self.pixel_scale = tel.diameter / (os * n)                          # [m / fine pixel]
        self.on = self.fine_pupil > 0
        rows = np.flatnonzero(self.on.any(axis=1))
        cols = np.flatnonzero(self.on.any(axis=0))
        lo, hi = min(rows[0], cols[0]), max(rows[-1], cols[-1]) + 1
        self._box = slice(lo, hi)
        self._pad = fft_size(2 * (hi - lo))
        self._box_pupil = self.fine_pupil[self._box, self._box]
        self.peak0 = float(self._psf(np.zeros_like(self._box_pupil)).max())
        self._linear: dict = {}
        self._calibrated = None

    # ---- science ------------------------------------------------------------------------
    def _psf(self, phase_box) -> np.ndarray:
        f = np.zeros((self._pad, self._pad), complex)
        m = self._box_pupil.shape[0]
        f[:m, :m] = self._box_pupil * np.exp(1j * phase_box)
        return np.abs(np.fft.fft2(f)) ** 2

    def psf(self, phase) -> np.ndarray:
        """Short-exposure PSF of a fine-grid phase [rad], in units of the
        diffraction-limited peak (so its maximum is the short-exposure Strehl)."""
        return self._psf(np.asarray(phase)[self._box, self._box]) / self.peak0

    # ---- the atmosphere -----------------------------------------------------------------
    def atmosphere(self, r0: float, L0: float = 25.0, layers=None, seed: int = 0, screens: str = "infinite",
                   duration: float | None = None) -> FrozenFlowAtmosphere:
        """Frozen-flow layers over the fine grid (default :data:`DEFAULT_LAYERS`); screens,
        duration: :class:`FrozenFlowAtmosphere` (``"fft"``: fast screens for `duration` s)."""
        return FrozenFlowAtmosphere(self.fine_pupil.shape[0], self.pixel_scale, r0, L0,
                                    layers=list(layers or DEFAULT_LAYERS), seed=seed, screens=screens,
                                    duration=duration)

    # ---- reconstructors -----------------------------------------------------------------
    def instrument_frame(self, commands) -> np.ndarray:
        """The truth sensor's noise-free detector frame for mirror `commands` (the loop's
        mirror on the fine grid, [rad at the sensing wavelength]): what a calibration on
        the instrument measures (a long average of push-pull frames on a bright source)."""
        return self.truth.clean_frame(self.dm_fine.phase(np.asarray(commands, dtype=np.float64)))

    def calibrated_model(self):
        """NOPE's calibrated real-time model (:func:`fwfs_rt.calibrated.fit_model`), fitted
        on first use to the instrument's frames alone (:meth:`instrument_frame`: the flat
        frame and push-pull frames through the loop's mirror) and cached: a
        :class:`fwfs_rt.calibrated.CalibratedModel`."""
        if self._calibrated is None:
            from ..calibrated import fit_model

            self._calibrated = fit_model(self.instrument_frame, self.model, self.dm)
        return self._calibrated

    def nope_sensor(self, model: str = "detector") -> Sensor:
        """The detector-grid sensor NOPE iterates on: the detector-sampled model or the
        calibrated one (``"fine"`` is not a detector-grid sensor: :meth:`reconstructor`)."""
        if model == "detector":
            return self.model
        if model == "calibrated":
            if not hasattr(self, "_calibrated_sensor"):
                self._calibrated_sensor = self.calibrated_model().sensor(
                    dtype="float64", threads=self.model.threads, planner=self.planner)
            return self._calibrated_sensor
        raise ValueError(f"model: expected 'detector' or 'calibrated' for a detector-grid sensor, got {model!r}")

    def linear(self, kind: str, regularisation: float = 1e-2, photons: float | None = 1e4,
               calibration: str = "instrument"):
        """The calibrated MVM (one interaction matrix, retuned per regularisation),
        PCuReD (taps calibrated at `photons`) or row-global PCuReD (``"pcured-rg"``,
        operators fitted with photon-noise samples at `photons`), cached. calibration:
        ``"instrument"`` (default: the MVM's interaction matrix and reference from
        push-pull frames of the truth sensor through the loop's mirror,
        :meth:`instrument_frame`; PCuReD's reference slopes from the truth's flat frame,
        its taps fitted on the model; row-global PCuReD's operators fitted on the truth's
        push-pull slope response through the loop's mirror and its reference from the
        truth's flat frame, :class:`fwfs_rt.PCuReD` ``measure=``) or ``"model"``
        (everything on the detector-sampled model: for row-global PCuReD its
        linearisation)."""
        if calibration not in CALIBRATIONS:
            raise ValueError(f"calibration: expected one of {CALIBRATIONS}, got {calibration!r}")
        if kind == "mvm":
            base = self._linear.get(("mvm", calibration))
            if base is None and self.cache is not None:
                key = ("mvm", calibration, float(regularisation))
                base = self._linear[("mvm", calibration)] = self._linear[key] = \
                    self._cached_mvm(calibration, regularisation)
            if base is None:
                measure = self.instrument_frame if calibration == "instrument" else None
                base = self._linear[("mvm", calibration)] = MVM(
                    self.model, self.dm, regularisation=regularisation, signal=self.mvm_signal,
                    measure=measure)
            key = ("mvm", calibration, float(regularisation))
            if key not in self._linear:
                if self.cache is not None:
                    self._linear[key] = self._cached_mvm(calibration, regularisation)
                else:
                    self._linear[key] = base if base.regularisation == regularisation else \
                        base.retuned(regularisation)
            return self._linear[key]
        if kind == "pcured":
            key = ("pcured", calibration, photons)
            if key not in self._linear:
                ref = self.instrument_frame(np.zeros(self.dm.actuators)) if calibration == "instrument" else None
                self._linear[key] = PCuReD(self.model, self.dm, photons=photons, reference_frame=ref)
            return self._linear[key]
        if kind == "pcured-rg":
            key = ("pcured-rg", calibration, photons)
            if key not in self._linear:
                measure = self.instrument_frame if calibration == "instrument" else None
                self._linear[key] = PCuReD(self.model, self.dm, preprocessing="row-global", photons=photons,
                                           measure=measure)
            return self._linear[key]
        raise ValueError(f"reconstructor: expected 'mvm', 'pcured' or 'pcured-rg', got {kind!r}")

    # ---- the calibration, once per configuration (a cache shared by processes) --------
    #: The push-pull amplitude of the MVMs' calibration [rad] (MVM's default).
    PUSH_PULL = 0.01

    def calibration_key(self, calibration: str) -> str:
        """A hash of everything the MVM's interaction matrix depends on: the telescope,
        the sensor, the signal, the FFTW planning, the calibration kind, the push-pull
        amplitude and the versions of the package and numpy (a cache made by other code
        is not reused)."""
        import fwfs_rt

        conf = dict(telescope=asdict(self.telescope), sensor=self.sensor_name, signal=self.mvm_signal,
                    planner=self.planner, calibration=calibration, amplitude=self.PUSH_PULL,
                    version=getattr(fwfs_rt, "__version__", ""), numpy=np.__version__)
        return hashlib.sha256(json.dumps(conf, sort_keys=True).encode()).hexdigest()[:16]

    def calibration_files(self, calibration: str, regularisation: float | None = None) -> dict:
        """The cache's files for `calibration`: ``interaction`` (D), ``reference`` and,
        with a `regularisation`, ``R`` (its regularised reconstructor)."""
        if self.cache is None:
            raise ValueError("cache: this system has no calibration cache (LoopSystem(cache=DIR))")
        stem = f"mvm-{calibration}-{self.calibration_key(calibration)}"
        files = {"interaction": self.cache / f"{stem}-D.npy", "reference": self.cache / f"{stem}-reference.npy"}
        if regularisation is not None:
            files["R"] = self.cache / f"{stem}-R-{float(regularisation)!r}.npy"
        return files

    def _measure(self, calibration: str):
        if calibration == "instrument":
            return self.instrument_frame
        return lambda c: self.model.intensity(self.dm.phase(c))

    def push_pull(self, actuators, calibration: str = "instrument") -> np.ndarray:
        """Columns `actuators` of the MVM's interaction matrix (a work unit of a
        calibration split over a sweep: :func:`fwfs_rt.sim.e2e.run_e2e`)."""
        if calibration not in CALIBRATIONS:
            raise ValueError(f"calibration: expected one of {CALIBRATIONS}, got {calibration!r}")
        return MVM.push_pull_columns(self.model, self.dm, self._measure(calibration), actuators,
                                     amplitude=self.PUSH_PULL, signal=self.mvm_signal)

    def reference_signal(self, calibration: str = "instrument") -> np.ndarray:
        """The MVM's reference: the signal of the flat frame (instrument or model)."""
        probe = MVM.__new__(MVM)
        probe._set_up(self.model, self.dm, 0.0, self.mvm_signal, self.PUSH_PULL)
        return probe.signal(self._measure(calibration)(np.zeros(self.dm.actuators)))

    def store_calibration(self, calibration: str, interaction, reference) -> None:
        """Write D and the reference into the cache (atomically: a reader sees the whole
        file or none)."""
        files = self.calibration_files(calibration)
        _save_atomic(files["interaction"], np.asarray(interaction, dtype=np.float64))
        _save_atomic(files["reference"], np.asarray(reference, dtype=np.float64))

    def solve_cached(self, calibration: str, regularisation: float) -> pathlib.Path:
        """R for `regularisation` from the cached D, written to the cache (if not there
        already); its path."""
        files = self.calibration_files(calibration, regularisation)
        if not files["R"].exists():
            mvm = self._cached_mvm(calibration, regularisation)
            _save_atomic(files["R"], mvm.R)
        return files["R"]

    def _cached_mvm(self, calibration: str, regularisation: float) -> MVM:
        """The MVM from the cache: D and the reference (calibrated here and stored when
        missing), R for `regularisation` (solved and stored when missing). The same bits
        as ``MVM(model, dm, measure=...)`` in this process (tests/test_sim_loop.py)."""
        files = self.calibration_files(calibration, regularisation)
        if files["interaction"].exists() and files["reference"].exists():
            D = np.load(files["interaction"], mmap_mode="r")
            ref = np.load(files["reference"])
        else:
            D = self.push_pull(np.arange(self.dm.actuators), calibration)
            ref = self.reference_signal(calibration)
            self.store_calibration(calibration, D, ref)
        R = np.load(files["R"], mmap_mode="r") if files["R"].exists() else None
        mvm = MVM.from_interaction(self.model, self.dm, D, ref, self.PUSH_PULL, regularisation=regularisation,
                                   signal=self.mvm_signal,
                                   calibrated_on="measured" if calibration == "instrument" else "model", R=R)
        if R is None:
            _save_atomic(files["R"], mvm.R)
        return mvm

    def reconstructor(self, kind: str, regularisation: float = LoopConfig.regularisation,
                      iterations: int = LoopConfig.iterations, prior: float = LoopConfig.prior,
                      photons: float | None = LoopConfig.photons, warm_after: int | None = None,
                      engine: str = "pipeline", calibration: str = LoopConfig.calibration,
                      og_amplitude: float = LoopConfig.og_amplitude, og_window: int = LoopConfig.og_window,
                      model: str = LoopConfig.model, nope_step: float | None = LoopConfig.nope_step,
                      **pipeline_options):
        """One of :data:`RECONSTRUCTORS` (frame in, commands out). The paper's four run
        through the real-time pipeline in float32 (:class:`fwfs_rt.Pipeline`: the seed
        alone, or `iterations` NOPE iterations per frame from the seed's phase and the fit
        regularised by `prior`), which also integrates; ``engine="python"`` gives the
        Python reconstructors instead (the MVM or PCuReD, :class:`fwfs_rt.NopeReconstructor`,
        float64 NOPE; the loop integrates), which the warm restart needs.
        ``"mvm+nope-fine"`` runs NOPE in command space on the truth's own oversampling
        (``m = os``), `prior` centred on the MVM's commands. warm_after: deprecated (the
        warm restart is the loop's: :func:`closed_loop`'s ``warm_after``).
        pipeline_options: more :class:`fwfs_rt.Pipeline` options (saturation,
        max_saturated, lock_factor, ...). calibration: the linear reconstructors'
        (:meth:`linear`). ``"mvm-og"``: :class:`fwfs_rt.reconstructors.OGMVM` on the MVM,
        probes of `og_amplitude`, an estimate every `og_window` frames (the loop
        integrates and adds its probes). model: NOPE's forward model for ``"mvm+nope"`` and
        ``"pcured+nope"`` (:data:`MODELS`): the detector-sampled model, the calibrated one
        (:meth:`calibrated_model`; the same pipeline on the fitted sensor) or ``"fine"``
        (command space on the truth's oversampling, as ``"mvm+nope-fine"``). nope_step: a
        fixed NOPE step for the command-space models (:data:`NOPE_STEP_MODELS`, and
        ``"mvm+nope-fine"``); None: steepest descent."""
        if kind not in RECONSTRUCTORS:
            raise ValueError(f"reconstructor: expected one of {RECONSTRUCTORS}, got {kind!r}")
        if model not in MODELS:
            raise ValueError(f"model: expected one of {MODELS}, got {model!r}")
        step = "steepest"
        if nope_step is not None:
            step = real_number("nope_step", nope_step, minimum=0.0, strict_minimum=True)
            if not (kind == "mvm+nope-fine" or (kind.endswith("+nope") and model in NOPE_STEP_MODELS)):
                raise ValueError(f"nope_step: a fixed step needs NOPE on a command-space model {NOPE_STEP_MODELS} "
                                 f"(or mvm+nope-fine), got reconstructor {kind!r} with model={model!r}")
        if kind.endswith("+nope") and model == "fine":
            kind = kind + "-fine"
        if kind.endswith("+nope") and model == "fine2":
            from ..reconstructors import OversampledNope

            seed = self.linear(kind.split("+")[0], regularisation, photons, calibration)
            return OversampledNope(seed, self.masks, m=FINE2_M, iterations=iterations, prior=prior,
                                   warm_after=warm_after, dtype="float32", step=step)
        if kind.endswith("+nope") and model == "subpixel":
            from ..reconstructors.subpixel import SubpixelNope

            if warm_after is not None:
                raise ValueError("warm_after: the subpixel model's NOPE starts every frame from its seed")
            seed = self.linear(kind.split("+")[0], regularisation, photons, calibration)
            return SubpixelNope(seed, m=SUBPIXEL_M, iterations=iterations, prior=prior, dtype=SUBPIXEL_DTYPE,
                                step=step)
        if engine not in ("pipeline", "python"):
            raise ValueError(f"engine: expected 'pipeline' or 'python', got {engine!r}")
        base = kind.split("+")[0]
        linear = self.linear(base if base == "pcured-rg" else base.split("-")[0], regularisation, photons,
                             calibration)
        if kind == "mvm-og":
            from ..reconstructors import OGMVM

            return OGMVM(linear, amplitude=og_amplitude, window=og_window)
        if engine == "pipeline" and warm_after is None and kind in PAPER_RECONSTRUCTORS + ("pcured-rg",):
            from ..pipeline import Pipeline

            sensor = self.nope_sensor(model) if kind.endswith("+nope") else self.model
            return Pipeline(sensor, self.dm, seed=linear, iterations=iterations if "+nope" in kind else 0,
                            prior=prior, dtype="float32", **pipeline_options)
        if kind.endswith("+nope"):
            return NopeReconstructor(linear, iterations=iterations, prior=prior, warm_after=warm_after,
                                     model=None if model == "detector" else self.nope_sensor(model))
        if kind.endswith("+nope-fine"):
            from ..reconstructors import OversampledNope

            return OversampledNope(linear, self.masks, m=self.telescope.os, iterations=iterations,
                                   prior=prior, warm_after=warm_after, step=step)
        return linear


def _save_atomic(path: pathlib.Path, array: np.ndarray) -> None:
    """np.save to a temporary file beside `path`, then renamed onto it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.save(fh, array)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@dataclass
class LoopResult:
    parameters: dict                   # the run's arguments
    strehl: float                      # long-exposure Strehl at the science wavelength
    marechal: float                    # exp(-mean residual variance) at the science wavelength
    residual_rms: np.ndarray           # per step [rad at the science wavelength]
    open_loop_rms: np.ndarray          # per step, the atmosphere alone [rad]
    short_strehl: np.ndarray           # per step
    seconds: dict = field(default_factory=dict)   # time per step of each part [s]
    nope: dict | None = None                      # NOPE's iterations and statuses, if it ran
    long_psf: np.ndarray | None = None            # mean PSF / diffraction-limited peak
    residual_map: np.ndarray | None = None        # last residual phase [rad, science], pupil
    statuses: dict | None = None                  # the pipeline's frame statuses, counted
    non_finite_commands: int = 0                  # steps whose commands were not finite
    actions: list = field(default_factory=list)   # the supervisor's reconfigurations: (step, what)
    stuck: dict = field(default_factory=dict)     # stuck actuators (command order) -> their command [rad]
    identified: list = field(default_factory=list)  # the supervisor's recalibrations: (step, shift fit, stuck)
    og_updates: list | None = None                # mvm-og: each optical-gain update (frame, probed gains)

    def to_json(self) -> dict:
        return {"parameters": self.parameters, "strehl": self.strehl, "marechal": self.marechal,
                "residual_rms_rad": self.residual_rms.tolist(),
                "open_loop_rms_rad": self.open_loop_rms.tolist(),
                "short_exposure_strehl": self.short_strehl.tolist(),
                "seconds_per_step": self.seconds, "nope": self.nope, "og_updates": self.og_updates}


class WarmRestart:
    """The paper's warm restart (sec. 3), kept by the loop: from the `after`-th frame
    since the loop closed on, an iterative reconstructor starts from its previous
    frame's estimate (``recon.last_estimate``) moved by what the mirror did since
    (``recon.estimate_shift(delta_commands)``, reported by :meth:`mirror_moved`); before
    that, and with ``after=None`` always, from its seed. A frame whose solver stopped on
    a guard leaves no estimate, and the next frame starts from the seed.

    Measured, the loop-closing transient must keep the seed's start: a warm state taken
    from the first frames of a loop closing on a large residual sits in a wrong basin of
    the non-linear model and carries it on (K band, r0 = 15.7 cm: 3 -> 50 rad in 200
    steps), while from a closed loop it is stable."""

    def __init__(self, recon, after: int | None):
        self.recon = recon
        self.after = None if after is None else integer("warm_after", after, minimum=1)
        self.state, self.frames, self.last_start = None, 0, None

    def start(self):
        """Count a frame; the start to pass to ``recon.reconstruct`` (None: the seed's)."""
        self.frames += 1
        warm = self.after is not None and self.state is not None and self.frames > self.after
        self.last_start = "warm" if warm else "seed"
        return self.state if warm else None

    def mirror_moved(self, delta_commands) -> None:
        if self.state is not None:
            self.state = self.state - self.recon.estimate_shift(delta_commands)

    def record(self) -> None:
        """Keep the estimate of the frame just reconstructed (if warm restarts are on)."""
        est = getattr(self.recon, "last_estimate", None)
        self.state = None if self.after is None or est is None else np.array(est, copy=True)


def closed_loop(system: LoopSystem | None = None, reconstructor="mvm", *,
                config: LoopConfig | None = None, telescope: Telescope | None = None,
                atmosphere: FrozenFlowAtmosphere | None = None, progress: bool = False,
                **parameters) -> LoopResult:
    """One closed loop (the system's sensor: by default the 4-sided unmodulated pyramid).

    system: a :class:`LoopSystem` to reuse (default: one made for `telescope`, default the
    scaled 8 m telescope). reconstructor: one of :data:`RECONSTRUCTORS` (made with the
    config's `regularisation`, `iterations`, `prior`, `photons`) or any object with
    ``reconstruct(frame) -> commands``. config: a :class:`LoopConfig` (default: its
    defaults); `parameters`: any of its fields, overriding it (``r0=0.1, gain=0.4``).
    atmosphere: a ready :class:`FrozenFlowAtmosphere` on the fine grid (it is stepped;
    pass a ``copy()``), else one from the config's `r0`, `L0`, `layers` and `seed`. The
    seed also seeds the detector noise (an independent stream), so runs with the same
    seed are paired: same turbulence, same noise draws.
    """
    if system is not None and telescope is not None:
        raise ValueError("telescope: give a telescope or a system (which has one), not both")
    if config is not None and not isinstance(config, LoopConfig):
        raise ValueError(f"config: expected a LoopConfig, got {type(config).__name__}")
    cfg = (config or LoopConfig()).replace(**parameters)
    system = system or LoopSystem(telescope)
    atm_seq, noise_seq, fault_seq = np.random.SeedSequence(cfg.seed).spawn(3)
    from ..pipeline import Pipeline
    from .faults import FaultInjector

    if isinstance(reconstructor, str):
        kind = reconstructor
        recon = system.reconstructor(kind, regularisation=cfg.regularisation, iterations=cfg.iterations,
                                     prior=cfg.prior, photons=cfg.photons, calibration=cfg.calibration,
                                     og_amplitude=cfg.og_amplitude, og_window=cfg.og_window, model=cfg.model,
                                     nope_step=cfg.nope_step,
                                     engine="python" if cfg.warm_after is not None else "pipeline",
                                     saturation=cfg.saturation, max_saturated=cfg.max_saturated,
                                     lock_factor=cfg.lock_factor)
    elif isinstance(reconstructor, Pipeline) or callable(getattr(reconstructor, "reconstruct", None)):
        kind, recon = type(reconstructor).__name__, reconstructor
    else:
        raise ValueError("reconstructor: expected a name from RECONSTRUCTORS, a fwfs_rt.Pipeline or an "
                         "object with reconstruct(frame)")
    if atmosphere is None:
        atmosphere = system.atmosphere(cfg.r0, cfg.L0, cfg.layers,
                                       seed=int(atm_seq.generate_state(1)[0]))
    elif atmosphere.M != system.fine_pupil.shape[0]:
        raise ValueError(f"atmosphere: expected one on the fine grid ({system.fine_pupil.shape[0]} "
                         f"pixels), got {atmosphere.M}")
    truth = system.truth
    truth.set_noise(cfg.photons, cfg.read_noise, cfg.background, noise_seq)
    params = dict(telescope=asdict(system.telescope), sensor=system.sensor_name,
                  mvm_signal=system.mvm_signal, reconstructor=kind, r0=atmosphere.r0,
                  L0=atmosphere.L0, layers=[asdict(la) for la in atmosphere.layers],
                  **{k: getattr(cfg, k) for k in ("sensing", "science", "gain", "leak", "steps", "settle",
                                                  "photons", "read_noise", "background", "regularisation",
                                                  "calibration", "model", "seed")})
    # a pipeline integrates itself; the iterative Python reconstructors (NopeReconstructor,
    # OversampledNope) may start from the loop's warm state; both report NOPE's work
    pipeline = isinstance(recon, Pipeline)
    warm = None
    if pipeline:
        recon.set_controller(gain=cfg.gain, leak=cfg.leak)
        iterative = recon.iterations > 0
        if cfg.warm_after is not None:
            raise ValueError("warm_after: the pipeline seeds every frame; use engine='python' "
                             "reconstructors for the warm restart")
        if iterative:
            params.update(iterations=recon.iterations, prior=recon.prior, warm_after=None, engine="pipeline")
    else:
        iterative = callable(getattr(recon, "estimate_shift", None))
        if iterative:
            after = cfg.warm_after if cfg.warm_after is not None else getattr(recon, "warm_after", None)
            warm = WarmRestart(recon, after)
            params.update(iterations=recon.iterations, prior=recon.prior, warm_after=warm.after)
            if cfg.nope_step is not None:      # absent otherwise: the default run's record unchanged
                params["nope_step"] = cfg.nope_step
    if callable(getattr(recon, "reset", None)):
        recon.reset()
    faults = FaultInjector(cfg.faults, system, np.random.default_rng(fault_seq)) if cfg.faults else None
    if faults is not None:
        params["faults"] = [asdict(f) for f in cfg.faults]
    # a probing reconstructor (mvm-og) adds its probe to the sent commands and reads the
    # applied ones
    probing = not pipeline and callable(getattr(recon, "probe", None))
    if probing:
        params.update(og_amplitude=recon.amplitude, og_window=recon.estimator.window)
    og_updates = None
    supervisor, step = None, [0]
    def instrument(c):
        """The real sensor's noise-free frame for commands c, as the system is now."""
        c = faults.applied(step[0], c) if faults is not None else c
        phase = system.dm_fine.phase(c)
        return truth.clean_frame(faults.sensor_phase(step[0], phase) if faults is not None else phase)

    if cfg.supervise:
        if not pipeline:
            raise ValueError("supervise: the supervisor reconfigures a pipeline; this reconstructor is not one")
        from .faults import Supervisor

        supervisor = Supervisor(recon, instrument, settle=cfg.settle)
        params["supervise"] = True
    if cfg.known_faults:
        # the lasting faults are there from the start and known: what the supervisor does
        # on a recalibration, before the first frame (the reachable level of such a loop)
        from .faults import Supervisor
        from ..reconstructors import MVM as _MVM

        if not pipeline or not isinstance(recon.seed, _MVM) or faults is None:
            raise ValueError("known_faults: needs faults and a pipeline with an MVM seed")
        (supervisor or Supervisor(recon, instrument, settle=cfg.settle))._recalibrate(0, "known from the start")
        params["known_faults"] = True
    statuses, non_finite = {}, 0
    on, dm_fine = system.on, system.dm_fine
    steps, settle, gain, leak = cfg.steps, cfg.settle, cfg.gain, cfg.leak
    commands = np.zeros(system.dm.actuators)
    delay = [np.zeros_like(commands), np.zeros_like(commands)]   # 2-frame delay
    long_psf = 0.0
    res_rms, open_rms, short = np.empty(steps), np.empty(steps), np.empty(steps)
    var_sum = 0.0
    parts = ("atmosphere", "mirror", "truth sensor", "reconstruction", "science")
    t_parts = dict.fromkeys(parts, 0.0)
    recon_parts: dict = {}
    nope_iters, nope_status, starts = [], {}, {}
    to_path = cfg.sensing / (2 * np.pi)
    last_applied = np.zeros_like(commands)
    bar = None
    if progress:
        bar = progress_bar(total=steps, desc=f"loop {kind} r0={atmosphere.r0 * 100:.1f} cm", unit="step",
                           leave=False)
    for t in range(steps):
        tick = [time.perf_counter()]
        atmosphere.step()
        opd_atm = atmosphere.phase(500e-9) * (500e-9 / (2 * np.pi))
        tick.append(time.perf_counter())
        applied = delay.pop(0)
        if faults is not None:
            applied = faults.applied(t, applied)
        residual_opd = opd_atm - dm_fine.phase(applied) * to_path
        tick.append(time.perf_counter())
        seen = residual_opd * (2 * np.pi / cfg.sensing)
        if faults is None:
            frame = truth.frame(seen)
        else:
            frame = faults.frame(t, truth.frame(faults.sensor_phase(t, seen), flux=faults.photons_scale(t)))
        tick.append(time.perf_counter())
        step[0] = t
        if frame is None:                       # no frame: the mirror keeps its commands
            if supervisor is not None:
                supervisor.after(t, None, None)
        elif pipeline:                          # frame in, integrated commands out
            before = commands
            out = recon.process(frame)
            commands = out.commands.astype(np.float64)
            statuses[recon.last_status] = statuses.get(recon.last_status, 0) + 1
            if supervisor is not None:
                c = recon.controller()
                ok = recon.last_status in ("ok", "seed_only") and c["gain"] > 0
                supervisor.after(t, frame, (commands - (1 - c["leak"]) * before) / c["gain"] if ok else None,
                                 out.residual_norms[0] if ok and recon.iterations > 0 else None, commands)
        else:
            if warm is not None:                # a warm restart follows the mirror
                warm.mirror_moved(applied - last_applied)
                auto = {"applied": applied} if getattr(recon, "auto", None) is not None else {}
                r = recon.reconstruct(frame, start=warm.start(), **auto)   # iterations="auto" sees the mirror
                warm.record()
                starts[warm.last_start] = starts.get(warm.last_start, 0) + 1
            elif probing:
                r = recon.reconstruct(frame, applied=applied)
            else:
                r = recon.reconstruct(frame)
            commands = (1 - leak) * commands + gain * np.asarray(r, dtype=np.float64)
        if iterative and frame is not None:
            nope_iters.append(recon.last_iterations)
            nope_status[recon.last_status] = nope_status.get(recon.last_status, 0) + 1
        if not np.all(np.isfinite(commands)):
            non_finite += 1
        last_applied = applied
        for k, v in getattr(recon, "last_timings", {}).items():
            recon_parts[k] = recon_parts.get(k, 0.0) + v
        delay.append(commands + recon.probe() if probing else commands.copy())
        tick.append(time.perf_counter())
        phi_sci = residual_opd * (2 * np.pi / cfg.science)
        res = piston_free(phi_sci, on)
        res_rms[t] = np.sqrt(np.mean(res ** 2))
        open_rms[t] = np.sqrt(np.mean(piston_free(opd_atm * (2 * np.pi / cfg.science), on) ** 2))
        p = system.psf(phi_sci)
        short[t] = p.max()
        if t >= settle:
            long_psf = long_psf + p
            var_sum += res_rms[t] ** 2
        tick.append(time.perf_counter())
        for k, a, b in zip(parts, tick[:-1], tick[1:]):
            t_parts[k] += b - a
        if bar is not None:
            bar.update()
            bar.set_postfix(residual=f"{res_rms[t]:.2f} rad", strehl=f"{short[t]:.2f}", refresh=False)
    if bar is not None:
        bar.close()
    long_psf = long_psf / (steps - settle)
    residual_map = np.full(on.shape, np.nan)
    residual_map[on] = res
    if probing:
        og_updates = [{"frame": t, "gains": g} for t, g in recon.updates]
    nope = None
    if iterative:
        nope = {"iterations_mean": float(np.mean(nope_iters)) if nope_iters else 0.0, "statuses": nope_status,
                "starts": starts if warm is not None else {"seed": steps},
                "seconds_per_step": {k: v / steps for k, v in recon_parts.items()}}
    return LoopResult(parameters=params, strehl=float(np.max(long_psf)),
                      marechal=float(np.exp(-var_sum / (steps - settle))),
                      residual_rms=res_rms, open_loop_rms=open_rms, short_strehl=short,
                      seconds={k: v / steps for k, v in t_parts.items()}, nope=nope,
                      long_psf=np.fft.fftshift(long_psf),
                      residual_map=residual_map, statuses=statuses if pipeline else None,
                      non_finite_commands=non_finite,
                      actions=[] if supervisor is None else list(supervisor.actions),
                      stuck={} if faults is None else faults.stuck(),
                      identified=[] if supervisor is None else list(supervisor.identified),
                      og_updates=og_updates)
