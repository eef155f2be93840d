"""The zonal matrix-vector-multiplication reconstructor (docs/spec.md section 5).

``MVM`` calibrates a push-pull interaction matrix of the mirror's active actuators on a
sensor model, forms the Laplacian-regularised reconstructor
``R = (D^T D + a' L^T L)^-1 D^T`` (``a' = a trace(D^T D) / trace(L^T L)``, `a` the
relative `regularisation`) and applies it in the C++ core as a float matrix-vector
product (``cpp/include/fwfs/mvm.hpp``). Calibration takes 2 sensor evaluations per
actuator; application is real time. :meth:`MVM.without` removes actuators (stuck ones)
from the reconstructor: their commands are 0, the others solved either on the others'
columns of D (the prior treats the removed ones as fixed) or with the removed ones'
columns held at a given response (the one they had before they stuck).
"""

from __future__ import annotations

import copy
import sys
import time

import numpy as np

from .. import _core
from .._checks import real_array, real_number
from ..mirror import FriedDM
from ..sensor import Sensor
from .base import Reconstructor

__all__ = ["MVM", "SIGNALS"]

#: The MVM's signals: the whole normalised frame, or the pupils-only slope maps.
SIGNALS = ("full-frame", "slopes")


def check_sensor_and_mirror(sensor, dm) -> None:
    """ValueError unless `sensor` is a :class:`Sensor` and `dm` a :class:`FriedDM` on its grid."""
    if not isinstance(sensor, Sensor):
        raise ValueError(f"sensor: expected a fwfs_rt.Sensor, got {type(sensor).__name__}")
    if not isinstance(dm, FriedDM):
        raise ValueError(f"dm: expected a fwfs_rt.FriedDM, got {type(dm).__name__}")
    if dm.pupil.shape != (sensor.N, sensor.N):
        raise ValueError(f"dm: its grid {dm.pupil.shape} must be the sensor's ({sensor.N}, {sensor.N})")


class MVM(Reconstructor):
    """Zonal MVM reconstructor: frame in, mirror commands out.

    sensor: the model whose signal geometry the MVM uses (and which it is calibrated on
    by default). dm: a :class:`FriedDM` on the sensor's grid. regularisation: relative
    weight `a` of the Laplacian prior. signal: ``"full-frame"`` (``s / sum s -
    reference``) or ``"slopes"`` (pupils-only ``[sx, sy]``, separated-image sensors).
    amplitude: push-pull amplitude [rad]. measure: how a frame is obtained for commands
    ``c`` during calibration, ``measure(c) -> (N, N) frame``: the instrument (as real
    systems calibrate: push-pull frames of the real sensor through the real mirror, and
    its flat frame as the reference); default the model, ``sensor.intensity(dm.phase(c))``.
    :meth:`from_frames` takes frames measured beforehand instead.
    """

    FILE_KIND = "mvm"

    def __init__(self, sensor: Sensor, dm: FriedDM, regularisation: float = 1e-2,
                 signal: str = "full-frame", amplitude: float = 0.01, progress: bool = False,
                 measure=None):
        self._set_up(sensor, dm, regularisation, signal, amplitude)
        if measure is None:
            def measure(c):
                return sensor.intensity(dm.phase(c))
            self.calibrated_on = "model"
        elif callable(measure):
            self.calibrated_on = "measured"
        else:
            raise ValueError("measure: expected a function commands -> (N, N) frame")
        a, n_act = self.amplitude, dm.actuators

        def pairs():
            c = np.zeros(n_act)
            for j in range(n_act):
                c[j] = a
                plus = measure(c.copy())
                c[j] = -a
                minus = measure(c.copy())
                c[j] = 0.0
                yield plus, minus
        self.interaction = self._interaction_matrix(pairs(), progress)
        self.reference = self.signal(measure(np.zeros(n_act)))
        self.R = self._solve(self.interaction, self.regularisation)
        self._install()

    @classmethod
    def from_frames(cls, sensor: Sensor, dm: FriedDM, plus, minus, reference, amplitude: float,
                    regularisation: float = 1e-2, signal: str = "full-frame") -> "MVM":
        """An MVM from push-pull frames measured beforehand: `plus` and `minus` (actuators,
        N, N), the frames with actuator j at +`amplitude` and -`amplitude` [rad] (the
        others at 0), and `reference`, the frame with every actuator at 0."""
        self = cls.__new__(cls)
        self._set_up(sensor, dm, regularisation, signal, amplitude)
        shape = (dm.actuators, sensor.N, sensor.N)
        p, m = np.asarray(plus), np.asarray(minus)
        if p.shape != shape or m.shape != shape:
            raise ValueError(f"plus, minus: expected push-pull frames of shape {shape}, got {p.shape} and {m.shape}")
        self.calibrated_on = "measured"
        self.interaction = self._interaction_matrix(zip(p, m), False)
        self.reference = self.signal(reference)
        self.R = self._solve(self.interaction, self.regularisation)
        self._install()
        return self

    @classmethod
    def from_interaction(cls, sensor: Sensor, dm: FriedDM, interaction, reference, amplitude: float,
                         regularisation: float = 1e-2, signal: str = "full-frame",
                         calibrated_on: str = "measured", R=None) -> "MVM":
        """An MVM from an interaction matrix (signal length, actuators) and a reference
        signal computed beforehand (e.g. by :meth:`push_pull_columns` in chunks on a
        cluster, or loaded from a calibration cache): the same MVM, bit for bit, as the
        one calibrated here from the same frames. R: its regularised reconstructor
        (actuators, signal length) if already solved for `regularisation` (else solved
        here)."""
        self = cls.__new__(cls)
        self._set_up(sensor, dm, regularisation, signal, amplitude)
        shape = (self._calib.signal_length, dm.actuators)
        D = np.asarray(interaction)
        if D.shape != shape or D.dtype != np.float64 or not np.isfinite(D).all():
            raise ValueError(f"interaction: expected a finite float64 array of shape {shape}, "
                             f"got {D.dtype} {D.shape}")
        ref = np.asarray(reference)
        if ref.shape != (shape[0],) or ref.dtype != np.float64:
            raise ValueError(f"reference: expected a float64 signal of shape ({shape[0]},), got {ref.dtype} {ref.shape}")
        self.calibrated_on = str(calibrated_on)
        self.interaction, self.reference = D, ref
        if R is None:
            self.R = self._solve(D, self.regularisation)
        else:
            R = np.asarray(R)
            if R.shape != shape[::-1] or R.dtype != np.float64:
                raise ValueError(f"R: expected a float64 array of shape {shape[::-1]}, got {R.dtype} {R.shape}")
            self.R = R
        self._install()
        return self

    @staticmethod
    def push_pull_columns(sensor: Sensor, dm: FriedDM, measure, actuators, amplitude: float = 0.01,
                          signal: str = "full-frame") -> np.ndarray:
        """Columns `actuators` of the interaction matrix that ``MVM(sensor, dm,
        measure=measure, amplitude=amplitude, signal=signal)`` calibrates (the same
        arithmetic, so the same bits): (signal length, len(actuators)). A calibration
        split into chunks of actuators (work units of a sweep) and assembled in order is
        the in-process one."""
        probe = MVM.__new__(MVM)
        probe._set_up(sensor, dm, 0.0, signal, amplitude)
        a = probe.amplitude
        idx = np.asarray(actuators, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= dm.actuators):
            raise ValueError(f"actuators: expected indices in [0, {dm.actuators}), got {idx.min()}..{idx.max()}")
        D = np.empty((probe._calib.signal_length, idx.size))
        c = np.zeros(dm.actuators)
        for k, j in enumerate(idx):
            c[j] = a
            plus = measure(c.copy())
            c[j] = -a
            minus = measure(c.copy())
            c[j] = 0.0
            D[:, k] = (probe.signal(plus) - probe.signal(minus)) / (2 * a)
        return D

    def _set_up(self, sensor, dm, regularisation, signal, amplitude) -> None:
        check_sensor_and_mirror(sensor, dm)
        if signal not in SIGNALS:
            raise ValueError(f"signal: expected one of {SIGNALS}, got {signal!r}")
        self.regularisation = real_number("regularisation", regularisation, minimum=0.0)
        self.amplitude = real_number("amplitude", amplitude, minimum=0.0, strict_minimum=True)
        self.sensor, self.dm, self.signal_kind = sensor, dm, signal
        self.excluded = np.zeros(dm.actuators, bool)
        self.held_columns = None
        if signal == "slopes":
            sensor.images  # ValueError when the images are not separated
        self._calib = self._make_core(np.float64)

    # ---- calibration --------------------------------------------------------------
    def signal(self, frame) -> np.ndarray:
        """The raw signal of a frame (float64), as the real-time path computes it."""
        f = real_array("frame", frame, (self.sensor.N, self.sensor.N), np.float64)
        out = np.empty(self._calib.signal_length)
        if not self._calib.signal(f, out):
            raise ValueError("frame: has no positive flux")
        return out

    def _interaction_matrix(self, pairs, progress) -> np.ndarray:
        """D from (plus, minus) frame pairs, one per active actuator, in order."""
        n_act = self.dm.actuators
        D = np.empty((self._calib.signal_length, n_act))
        t0 = time.perf_counter()
        for j, (plus, minus) in enumerate(pairs):
            D[:, j] = (self.signal(plus) - self.signal(minus)) / (2 * self.amplitude)
            if progress and (j + 1) % max(1, n_act // 10) == 0:
                print(f"interaction matrix: {j + 1}/{n_act} actuators "
                      f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        return D

    @staticmethod
    def _regularised(D, L, a) -> np.ndarray:
        """(D^T D + a' L^T L)^-1 D^T with a' = a trace(D^T D) / trace(L^T L)."""
        DtD, LtL = D.T @ D, L.T @ L
        return np.linalg.solve(DtD + a * np.trace(DtD) / np.trace(LtL) * LtL, D.T)

    def _solve(self, D, a) -> np.ndarray:
        L = self.dm.laplacian()
        keep = ~getattr(self, "excluded", np.zeros(D.shape[1], bool))
        if keep.all():
            return self._regularised(D, L, a)
        held = getattr(self, "held_columns", None)
        if held is not None:
            # the excluded actuators are reconstructed with the response they had (their
            # part of the signal is not put on their neighbours) and their rows of R are 0
            D = D.copy()
            D[:, ~keep] = held
            R = self._regularised(D, L, a)
            R[~keep] = 0.0
            return R
        # the excluded actuators' columns leave D, and the prior holds them at 0 (their
        # columns of L leave it: c_j = 0 there); their rows of R are 0
        R = np.zeros((D.shape[1], D.shape[0]))
        R[keep] = self._regularised(D[:, keep], L[:, keep], a)
        return R

    def without(self, actuators, held=None) -> "MVM":
        """A new MVM (sharing this one's interaction matrix and reference) whose
        reconstructor leaves out `actuators` (indices in command order, e.g. stuck ones):
        their rows of R are 0. held: None (the others are solved without their columns of
        D, so their part of the signal goes to their neighbours) or an interaction matrix
        of D's shape, e.g. the one measured before they stuck: they are then reconstructed
        with its columns, so their part of the signal stays theirs and is not applied
        (measured on the default loop with a stuck actuator, README "The loop through
        faults": the neighbours' compensation raised the residual from 0.49 to 0.52 rad)."""
        idx = np.asarray(actuators, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.dm.actuators):
            raise ValueError(f"actuators: expected indices in [0, {self.dm.actuators}), got {idx.tolist()}")
        new = copy.copy(self)
        new.excluded = np.zeros(self.dm.actuators, bool)
        new.excluded[idx] = True
        if new.excluded.all():
            raise ValueError("actuators: cannot leave out every actuator")
        new.held_columns = None
        if held is not None:
            h = real_array("held", held, self.interaction.shape, np.float64)
            new.held_columns = np.array(h[:, new.excluded])
        new.R = new._solve(new.interaction, new.regularisation)
        new._install()
        return new

    def _make_core(self, dtype):
        """The C++ signal/MVM object in `dtype`, with the sensor's image geometry."""
        geometry = self.sensor.geometry_core(dtype) if self.signal_kind == "slopes" else None
        cls = _core.MVMF32 if dtype == np.float32 else _core.MVMF64
        return cls(self.sensor.N, self.signal_kind, geometry)

    def _install(self):
        self._core = self._make_core(np.float32)
        self._core.set_reconstructor(np.ascontiguousarray(self.R, np.float32),
                                     np.ascontiguousarray(self.reference, np.float32))

    def retune(self, regularisation: float) -> None:
        """A new regularisation with the same interaction matrix (no recalibration)."""
        self.regularisation = real_number("regularisation", regularisation, minimum=0.0)
        self.R = self._solve(self.interaction, self.regularisation)
        self._install()

    def retuned(self, regularisation: float) -> "MVM":
        """A new MVM with another regularisation, sharing this one's interaction matrix."""
        new = copy.copy(self)
        new.retune(regularisation)
        return new

    # ---- application ----------------------------------------------------------------
    def reconstruct(self, frame) -> np.ndarray:
        """Mirror commands (float32, actuators) for a frame (N, N). ValueError for a
        frame that is not finite or has no flux (the core's status, kept in
        :attr:`last_status`: ``non_finite_frame``, ``no_flux``, ``non_finite_result``)."""
        f = np.asarray(frame)
        if f.shape != (self.sensor.N, self.sensor.N) or f.dtype.kind not in "fiu":
            raise ValueError(f"frame: expected a real array of shape {(self.sensor.N,) * 2}")
        f = np.ascontiguousarray(f, np.float32)
        out = np.empty(self.dm.actuators, np.float32)
        t0 = time.perf_counter()
        status = self._core.reconstruct(f, out)     # fwfs::MvmStatus: ok, non_finite_frame, ...
        self.last_status = status
        if status != "ok":
            raise ValueError(f"frame: must be finite with positive flux and a finite "
                             f"reconstruction (status {status})")
        self.last_timings = {"reconstruction": time.perf_counter() - t0}
        return out

    # ---- persistence ------------------------------------------------------------------
    def _arrays(self) -> dict:
        return dict(R=self.R, reference=self.reference, interaction=self.interaction,
                    regularisation=self.regularisation, amplitude=self.amplitude,
                    signal=self.signal_kind, calibrated_on=self.calibrated_on, excluded=self.excluded,
                    **({} if getattr(self, "held_columns", None) is None else {"held_columns": self.held_columns}))

    @classmethod
    def _from_arrays(cls, z, sensor, dm) -> "MVM":
        check_sensor_and_mirror(sensor, dm)
        self = cls.__new__(cls)
        self.sensor, self.dm, self.signal_kind = sensor, dm, str(z["signal"])
        self.calibrated_on = str(z.get("calibrated_on", "model"))
        self.regularisation, self.amplitude = float(z["regularisation"]), float(z["amplitude"])
        self.R, self.reference, self.interaction = z["R"], z["reference"], z["interaction"]
        self.excluded = np.asarray(z["excluded"], bool) if "excluded" in z else np.zeros(dm.actuators, bool)
        self.held_columns = np.asarray(z["held_columns"], np.float64) if "held_columns" in z else None
        self._calib = self._make_core(np.float64)
        self._install()
        return self

    def __repr__(self) -> str:
        return (f"MVM(signal={self.signal_kind!r}, regularisation={self.regularisation:g}, "
                f"actuators={self.dm.actuators})")
