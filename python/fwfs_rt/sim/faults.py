"""Faults injected into the closed loop, from a schedule in its config
(``LoopConfig(faults=(Fault(...), ...))``), and the fault table of ``fwfs-rt faults``.

Each fault acts on one part of the simulated system from step `start` for `duration`
steps (0: until the end of the run, a permanent fault):

- ``drop``: no frame arrives; the reconstructor is not called and the mirror keeps its
  commands (a lost detector read-out);
- ``repeat``: the previous frame arrives again (a stale buffer);
- ``nan``: the pixels of `region` read NaN (a read-out glitch);
- ``saturate``: the pixels of `region` read `value` [frame units] (a saturated spot, the
  detector's full well);
- ``dead``: `count` pixels, drawn once from the loop's seed, read 0 (unknown to the
  reconstructor);
- ``cloud``: the flux falls to the fraction `value` (photon noise and read noise as a
  real detector would give them);
- ``pupil_shift``: the sensor sees the residual phase shifted by `shift` detector pixels
  along x (a misregistration of the sensor's pupil against the mirror; whole fine-grid
  pixels, so `shift * os` is rounded);
- ``stuck_actuator``: actuator `actuator` (-1: the one nearest the pupil's centre) keeps
  the command it had when the fault began (or `stuck_at` [rad], when given).

:func:`fault_table` runs every fault of a schedule, one per loop, against the same loop
without it (the same seed: the same turbulence and noise), for each reconstructor, and
reports the frames refused, the long-exposure Strehl lost, the frames the residual
needs to come back to its level before the fault, and any non-finite command.
"""

from __future__ import annotations

import csv
import json
import pathlib
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from .._checks import integer, real_number

__all__ = ["Fault", "FAULT_KINDS", "DEFAULT_FAULTS", "DEFAULT_RECONSTRUCTORS", "FaultInjector", "Supervisor",
           "fault_table", "fault_markdown", "write_fault_outputs"]

FAULT_KINDS = ("drop", "repeat", "nan", "saturate", "dead", "cloud", "pupil_shift", "stuck_actuator")


@dataclass(frozen=True)
class Fault:
    """One fault of a schedule (see the module docstring)."""

    kind: str
    start: int                          # first faulty step [frames]
    duration: int = 1                   # faulty steps [frames]; 0: until the end
    region: tuple = (0, 8, 0, 8)        # nan, saturate: rows r0:r1, columns c0:c1 [detector pixels]
    value: float = 0.0                  # saturate: the reading [frame units]; cloud: the flux kept
    count: int = 0                      # dead: how many pixels
    shift: float = 0.5                  # pupil_shift: [detector pixels] along x
    actuator: int = -1                  # stuck_actuator: its index (-1: the central one)
    stuck_at: float | None = None       # stuck_actuator: its command [rad] (None: the one it had)

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"faults: kind expected one of {FAULT_KINDS}, got {self.kind!r}")
        integer("faults: start", self.start, minimum=0)
        integer("faults: duration", self.duration, minimum=0)
        if len(self.region) != 4 or not all(isinstance(v, (int, np.integer)) for v in self.region):
            raise ValueError(f"faults: region expected (r0, r1, c0, c1) in pixels, got {self.region!r}")
        real_number("faults: value", self.value)
        integer("faults: count", self.count, minimum=0)
        real_number("faults: shift", self.shift)
        integer("faults: actuator", self.actuator, minimum=-1)
        if self.stuck_at is not None:
            real_number("faults: stuck_at", self.stuck_at)
        if self.kind == "cloud" and not 0 < self.value <= 1:
            raise ValueError(f"faults: a cloud keeps a flux fraction in (0, 1], got {self.value}")

    def active(self, t: int) -> bool:
        """True at step t."""
        return t >= self.start and (self.duration == 0 or t < self.start + self.duration)

    @property
    def end(self) -> int | None:
        """The first step after the fault, None for a permanent one."""
        return None if self.duration == 0 else self.start + self.duration

    def label(self) -> str:
        span = "from then on" if self.duration == 0 else f"{self.duration} frames"
        what = {"nan": "NaN burst", "saturate": "saturated region", "dead": f"{self.count} dead pixels",
                "cloud": f"cloud ({100 * (1 - self.value):.0f} % flux drop)",
                "pupil_shift": f"{self.shift:g}-pixel pupil shift", "stuck_actuator": "stuck actuator",
                "drop": "dropped frames", "repeat": "repeated frames"}[self.kind]
        return f"{what}, {span}"


#: The schedule of the fault table: one fault at a time, each from step 150.
DEFAULT_FAULTS = (
    Fault("drop", 150, 5),
    Fault("repeat", 150, 5),
    Fault("nan", 150, 10, region=(0, 32, 0, 32)),
    Fault("saturate", 150, 20, region=(6, 14, 6, 14), value=1.0),
    Fault("dead", 150, 0, count=20),
    Fault("cloud", 150, 50, value=0.1),
    Fault("pupil_shift", 150, 0, shift=0.5),
    Fault("stuck_actuator", 150, 0),
)


class FaultInjector:
    """Applies a schedule inside :func:`fwfs_rt.sim.loop.closed_loop` (its hooks are
    called at the points of a step where each fault acts)."""

    def __init__(self, faults, system, rng: np.random.Generator):
        self.faults = tuple(faults)
        N = system.model.N
        self._dead = {}
        self._stuck = {}
        for i, f in enumerate(self.faults):
            r0, r1, c0, c1 = f.region
            if f.kind in ("nan", "saturate") and not (0 <= r0 < r1 <= N and 0 <= c0 < c1 <= N):
                raise ValueError(f"faults: region {f.region} outside the {N} x {N} detector")
            if f.kind == "dead":
                self._dead[i] = rng.choice(N * N, size=f.count, replace=False)
            if f.kind == "stuck_actuator" and f.actuator >= system.dm.actuators:
                raise ValueError(f"faults: actuator {f.actuator} >= {system.dm.actuators} actuators")
        pos = system.dm.positions
        centre = np.argmin(np.sum((pos - pos.mean(axis=0)) ** 2, axis=1))
        self._centre = int(centre)
        self._os = system.telescope.os
        self._prev = None

    def stuck(self) -> dict:
        """{actuator index (command order): its stuck command [rad]} of the stuck faults
        begun so far."""
        return {self.actuator_of(self.faults[i]): v for i, v in self._stuck.items()}

    def actuator_of(self, f: Fault) -> int:
        """The actuator (command order) a stuck_actuator fault acts on."""
        return self._centre if f.actuator < 0 else f.actuator

    def photons_scale(self, t: int) -> float:
        return float(np.prod([f.value for f in self.faults if f.kind == "cloud" and f.active(t)]))

    def sensor_phase(self, t: int, phase: np.ndarray) -> np.ndarray:
        """The fine-grid phase [rad] the sensor sees (a misregistered pupil)."""
        for f in self.faults:
            if f.kind == "pupil_shift" and f.active(t):
                phase = np.roll(phase, int(round(f.shift * self._os)), axis=1)
        return phase

    def applied(self, t: int, commands: np.ndarray) -> np.ndarray:
        """The commands the mirror really takes (stuck actuators)."""
        out = commands
        for i, f in enumerate(self.faults):
            if f.kind == "stuck_actuator" and f.active(t):
                j = self._centre if f.actuator < 0 else f.actuator
                if i not in self._stuck:
                    self._stuck[i] = float(commands[j]) if f.stuck_at is None else float(f.stuck_at)
                out = out.copy() if out is commands else out
                out[j] = self._stuck[i]
        return out

    def frame(self, t: int, frame: np.ndarray) -> np.ndarray | None:
        """The frame the reconstructor receives at step t (None: no frame)."""
        prev, self._prev = self._prev, frame
        out = frame
        for i, f in enumerate(self.faults):
            if not f.active(t):
                continue
            if f.kind == "drop":
                return None
            if f.kind == "repeat" and prev is not None:
                out = prev.copy()
                self._prev = prev
            elif f.kind in ("nan", "saturate"):
                out = out.copy()
                r0, r1, c0, c1 = f.region
                out[r0:r1, c0:c1] = np.nan if f.kind == "nan" else f.value
            elif f.kind == "dead":
                out = out.copy()
                out.flat[self._dead[i]] = 0.0
        return out


class Supervisor:
    """What an RTC's supervisor does beside the loop, through the pipeline's lock-free
    reconfiguration (:meth:`fwfs_rt.Pipeline.reconfigure`; the loop never waits):

    - **stuck pixels**: a pixel whose reading has not changed by a single bit for
      `stuck_frames` frames in a row (a dead, stuck or saturated pixel: noise changes
      every live one; a frame equal to the last one everywhere is a repeated frame and
      does not count) joins the bad-pixel map, and the pipeline gets the new map; a
      flagged pixel that has changed at every one of `stuck_frames` frames in a row
      leaves it again;
    - **degradation**: when a signal of the loop's health, averaged over `window`
      frames, stays above `degraded` times its level before (the average over the
      `window` frames up to `settle`) for `patience` frames, the instrument is
      recalibrated. The signal is NOPE's first residual norm when the pipeline runs
      NOPE (the seed's misfit to the model: measured 1.04x its level in a fault-free
      loop, 3x after a 0.5-pixel pupil shift), else the reconstruction's rms (which
      turbulence alone moves by up to 1.8x, hence `degraded_increments`);
    - **wind-up**: when one actuator's integrated command stays beyond `windup` times
      the median magnitude of the others' for `patience` frames (an integrator pushing
      an actuator that does not answer), the instrument is recalibrated too;
    - **recalibration**: push-pull frames of the real sensor through the real mirror,
      as they are now (e.g. misregistered, an actuator stuck), give the new interaction
      matrix D. Compared with the one measured before the faults (D_ref, at the
      pipeline's registration; measured on the instrument here when the seed was
      calibrated on the model), it tells (:mod:`fwfs_rt.registration`) which actuators
      no longer answer (column response below `dead_ratio` of their reference) and the
      mirror's shift as the sensor sees it (least-squares fit of D by D_ref's columns
      interpolated to a moved mirror; never the injector's true shift). The
      pipeline gets, in one reconfiguration, the new seed (the MVM of D with the stuck
      actuators left out: their columns held at D_ref's, their commands 0,
      :meth:`fwfs_rt.MVM.without`), and its mirror re-registered (moved by the identified
      shift when it exceeds `min_shift` pixels, the stuck actuators frozen: NOPE's seed
      phase and commands fit follow). The new calibration's level, measured over the
      `window` frames from `rebase` frames after the swap, is the reference from then
      on. The push-pull frames are taken noise-free and the time they would take is not
      simulated: an idealised operator.

    `measure(c)` gives the instrument's frame for commands c."""

    def __init__(self, pipeline, measure, settle: int, stuck_frames: int = 5, degraded: float = 1.5,
                 degraded_increments: float = 2.5, window: int = 20, patience: int = 20, rebase: int = 50,
                 windup: float = 8.0, dead_ratio: float = 0.1, min_shift: float = 0.05, reset: bool = True):
        from ..reconstructors import MVM

        self.pipeline, self.measure = pipeline, measure
        self.settle, self.stuck_frames = settle, stuck_frames
        self.degraded = degraded if pipeline.iterations > 0 else degraded_increments
        self.window, self.patience, self.rebase = window, patience, rebase
        self.windup, self.dead_ratio, self.min_shift, self.reset = windup, dead_ratio, min_shift, reset
        self._answering = set()           # actuators that wound up but answered the push-pull
        self._winding = None
        self._last = None
        self._same = self._moving = None
        self._bad = None
        self._rms, self._level, self._above = [], None, 0
        self._wound = 0
        self._level_at = settle                     # the frame count at which the level is (re)measured
        self.actions: list = []           # (step, what) of every reconfiguration handed over
        self.identified: list = []        # (step, identify_shift's dict, stuck actuators) of every recalibration
        seed = pipeline.seed
        self._reference = None            # D_ref: the interaction matrix at the pipeline's registration
        self._reference_shift = np.asarray(pipeline.dm.shift, np.float64)
        if isinstance(seed, MVM):
            self._reference = seed.interaction if seed.calibrated_on == "measured" else MVM(
                seed.sensor, seed.dm, regularisation=seed.regularisation, signal=seed.signal_kind,
                amplitude=seed.amplitude, measure=measure).interaction

    def after(self, t: int, frame, increment, misfit=None, commands=None) -> None:
        """Called after step t's frame (None when none came) with the reconstruction's
        increment (the integrated commands' change over the gain; None when refused),
        NOPE's first residual norm (None without NOPE) and the integrated commands."""
        if frame is not None and not (self._last is not None and np.array_equal(frame, self._last)):
            # (a frame equal to the last one in every pixel is a repeated frame, not stuck
            # pixels: it does not count)
            f = np.asarray(frame)
            if self._last is None:
                self._same = np.zeros(f.shape, int)
                self._moving = np.zeros(f.shape, int)
                self._bad = np.zeros(f.shape, bool)
            else:
                same = f == self._last
                self._same = np.where(same, self._same + 1, 0)
                self._moving = np.where(same, 0, self._moving + 1)
            self._last = f.copy()
            flagged = (self._same >= self.stuck_frames) & ~self._bad
            cleared = (self._moving >= self.stuck_frames) & self._bad
            if (flagged.any() or cleared.any()) and \
                    self.pipeline.reconfigure(bad_pixels=(self._bad | flagged) & ~cleared):
                self._bad = (self._bad | flagged) & ~cleared
                what = [f"+{int(flagged.sum())}"] * bool(flagged.any()) + [f"-{int(cleared.sum())}"] * bool(cleared.any())
                self.actions.append((t, f"bad-pixel map {' '.join(what)} pixels"))
        if increment is None:
            return
        self._rms.append(float(misfit) if misfit is not None else
                         float(np.sqrt(np.mean(np.asarray(increment, np.float64) ** 2))))
        if commands is not None and len(self._rms) > self.settle:
            u = np.abs(np.asarray(commands, np.float64))
            u[self.pipeline.dm.frozen_mask()] = 0.0     # a frozen actuator is held, not wound up
            u[list(self._answering)] = 0.0              # ... nor one found alive (an unsensed edge one)
            j = int(np.argmax(u))
            others = np.median(np.delete(u, j))
            self._wound = self._wound + 1 if u[j] > self.windup * max(others, 1e-12) else 0
            self._winding = j if self._wound else None
        if len(self._rms) == self._level_at:
            self._level = float(np.mean(self._rms[-self.window:]))
            self._above = 0
        degraded = False
        if self._level is not None and len(self._rms) >= self._level_at + self.window:
            now = float(np.mean(self._rms[-self.window:]))
            self._above = self._above + 1 if now > self.degraded * self._level else 0
            degraded = self._above >= self.patience
        if degraded or self._wound >= self.patience:
            self._recalibrate(t, "wind-up" if not degraded else "degraded")

    def _recalibrate(self, t: int, why: str) -> None:
        from ..reconstructors import MVM
        from ..registration import identify_shift, unresponsive

        old = self.pipeline.seed
        if not isinstance(old, MVM) or self.pipeline._core.pending:   # only an MVM seed is recalibrated here
            return
        seed = MVM(old.sensor, old.dm, regularisation=old.regularisation, signal=old.signal_kind,
                   amplitude=old.amplitude, measure=self.measure)
        dm = self.pipeline.dm
        stuck = unresponsive(seed.interaction, self._reference, old.dm, self.dead_ratio)
        found = identify_shift(seed.interaction, self._reference, old.dm, exclude=stuck)
        self.identified.append((t, found, stuck.tolist()))
        if why == "wind-up" and self._winding is not None and self._winding not in stuck:
            self._answering.add(self._winding)
        shift = np.asarray(found["shift"])
        # D_ref was measured at the registration the pipeline had then: the shift found is
        # relative to that one
        registration = self._reference_shift + (shift if np.max(np.abs(shift)) > self.min_shift else 0.0)
        grid = np.flatnonzero(dm.active.ravel())
        frozen = np.union1d(dm.frozen, grid[stuck])
        mirror = dm.registered(shift=tuple(registration), frozen=frozen)
        if len(frozen):
            seed = seed.without(np.flatnonzero(np.isin(grid, frozen)), held=self._reference)
        if self.pipeline.reconfigure(seed=seed, mirror=mirror):
            what = [f"seed recalibrated on the instrument ({why})"]
            moved = bool(np.any(registration != np.asarray(dm.shift)))
            if moved:
                what.append(f"mirror re-registered by ({shift[0]:+.3f}, {shift[1]:+.3f}) px")
            new = np.setdiff1d(grid[stuck], dm.frozen)
            if len(new):
                what.append(f"actuator{'s' * (len(new) > 1)} {', '.join(map(str, new))} frozen")
            if self.reset and moved and t > 0:
                # re-registered: the integrator's state is projected on what the new
                # calibration senses, u <- R D u. What it holds was integrated through the
                # wrong registration, partly on actuators the sensor no longer sees (the
                # strip of the pupil the shift took out of its view), which the new
                # calibration would never take back (measured on the small telescope: the
                # residual stayed 1.6x the level of a loop registered from the start, 0.55
                # rad against 0.34); a plain reset re-closes the unmodulated pyramid's
                # loop on the whole turbulence, which took over 100 frames
                u = np.asarray(self.pipeline.commands, np.float64)
                self.pipeline.set_commands(seed.R @ (seed.interaction @ u))
                what.append("integrator projected")
            self.actions.append((t, "; ".join(what)))
            self._above, self._level, self._wound = 0, None, 0
            self._level_at = len(self._rms) + self.rebase + self.window   # a new reference level


def _recovery(residual, fault: Fault, window: int = 10, margin: float = 1.1, reachable=None) -> int | None:
    """Steps after the fault's end (its start for a permanent one) until the residual is
    back for good: from then to the end of the run its average over every `window`
    steps stays under `margin` times its mean over the 50 steps before the fault (0: it
    never left that level); None when the run ends above it (or too soon to tell).
    reachable: the residual per step of the paired loop that had the fault's lasting
    state from the start and knew it (a stuck actuator: its neighbours cannot make up
    for it, so the level before the fault is out of reach): the level is then that
    loop's own average over the same `window` steps."""
    residual = np.asarray(residual, dtype=np.float64)
    pre = float(np.mean(residual[max(0, fault.start - 50):fault.start]))
    begin = fault.start if fault.end is None else fault.end
    if len(residual) - begin < window:
        return None                      # the run ends before a window after the fault
    means = np.convolve(residual[begin:], np.ones(window) / window, mode="valid")
    level = pre if reachable is None else \
        np.convolve(np.asarray(reachable, np.float64)[begin:], np.ones(window) / window, mode="valid")
    above = np.flatnonzero(means > margin * level)
    if not len(above):
        return 0
    last = int(above[-1]) + 1            # the first window start after the last one above
    return last if last < len(means) else None


#: The reconstructors of the fault table and their loop parameters (the default K-band
#: experiment's tuning at 15.7 cm: docs/results/e2e_table.md).
DEFAULT_RECONSTRUCTORS = {"mvm": dict(gain=0.3, regularisation=1e-2),
                          "mvm+nope": dict(gain=0.2, regularisation=1e-2, prior=0.3, iterations=5)}


# ---- the fault table's work units -------------------------------------------------------
_SYSTEMS: dict = {}      # this process's LoopSystem, keyed by (telescope, sensor, MVM signal)


def _loop_system(key):
    from .loop import LoopSystem

    if key not in _SYSTEMS:
        _SYSTEMS.clear()                 # one calibration per process
        telescope, sensor, signal = key
        _SYSTEMS[key] = LoopSystem(telescope, sensor=sensor, mvm_signal=signal)
    return _SYSTEMS[key]


def _summary(res) -> dict:
    """What the table keeps of a loop."""
    return dict(residual_rms=res.residual_rms, statuses=res.statuses or {}, actions=list(res.actions),
                strehl=res.strehl, non_finite_commands=res.non_finite_commands, stuck=dict(res.stuck),
                identified=[(t, f, list(st)) for t, f, st in res.identified])


def _fault_loop(key, task) -> dict:
    """One loop of the table (a work unit) on this process's system for `key`."""
    from .loop import closed_loop

    kind, config = task
    return _summary(closed_loop(_loop_system(key), kind, config=config))


def fault_table(system, reconstructors=None, faults=DEFAULT_FAULTS, config=None,
                progress: bool = False, sweep=None) -> dict:
    """Every fault of `faults` in its own loop, for each reconstructor (a dict name ->
    LoopConfig changes, default :data:`DEFAULT_RECONSTRUCTORS`), against the same loop
    without faults (paired seeds): a dict with ``rows`` (fault, reconstructor, frames
    refused, lock resets, Strehl, Strehl lost, frames to recover, non-finite commands,
    the supervisor's actions) and ``runs`` (the residual per step of every loop).
    sweep: a :class:`fwfs_rt.cluster.Sweep` that runs the loops (each worker process
    calibrates its own copy of `system`: same telescope, sensor and MVM signal); default
    this process, on `system` itself. The table is the same either way."""
    from ..pipeline import REFUSED
    from .loop import LoopConfig, closed_loop

    cfg = config or LoopConfig(steps=400, settle=100)
    if reconstructors is None:
        reconstructors = DEFAULT_RECONSTRUCTORS
    elif not isinstance(reconstructors, dict):
        reconstructors = {k: {} for k in reconstructors}
    rows, runs = [], {}
    t0 = time.perf_counter()
    tasks = []                 # per reconstructor: the loop without faults, then one per fault
    for kind, changes in reconstructors.items():
        base = cfg.replace(**changes)
        tasks.append((kind, replace(base, faults=())))
        tasks += [(kind, replace(base, faults=(f,))) for f in faults]
    import functools

    key = (system.telescope, system.sensor_name, system.mvm_signal)
    if sweep is not None:
        results = sweep.map(functools.partial(_fault_loop, key), tasks, progress=progress,
                            label="faults", unit="loop")
    else:
        bar = None
        if progress:
            from .._extras import progress_bar

            bar = progress_bar(total=len(tasks), desc="faults", unit="loop")
        results = []
        for kind, c in tasks:
            results.append(_summary(closed_loop(system, kind, config=c)))
            if bar is not None:
                bar.update()
        if bar is not None:
            bar.close()
    it = iter(results)
    done = {}
    for kind in reconstructors:
        done[(kind, "none")] = next(it)
        for f in faults:
            done[(kind, f)] = next(it)
    # a stuck actuator cannot be made up for, and a pupil shift leaves a strip of the
    # science pupil unsensed: the reachable level of a lasting fault is the paired loop
    # that has it from the start (the actuator stuck at the same command) and knows it
    # (the supervisor's recalibration, identification and re-registration before the
    # first frame)
    known = []
    for kind, changes in reconstructors.items():
        base = cfg.replace(**changes)
        for f in faults:
            if f.kind == "stuck_actuator" and done[(kind, f)]["stuck"]:
                (j, v), = done[(kind, f)]["stuck"].items()
                known.append(((kind, f), (kind, replace(base, faults=(replace(f, start=0, stuck_at=v),),
                                                         known_faults=True))))
            elif f.kind == "pupil_shift" and f.duration == 0:
                known.append(((kind, f), (kind, replace(base, faults=(replace(f, start=0),), known_faults=True))))
    if known:
        if sweep is not None:
            more = sweep.map(functools.partial(_fault_loop, key), [t for _, t in known], progress=progress,
                             label="reachable", unit="loop")
        else:
            more = [_summary(closed_loop(system, k, config=c)) for _, (k, c) in known]
        reach = {what: r for (what, _), r in zip(known, more)}
    else:
        reach = {}
    for kind in reconstructors:
        ref = done[(kind, "none")]
        runs[(kind, "none")] = ref["residual_rms"]
        for f in faults:
            res = done[(kind, f)]
            runs[(kind, f.kind)] = res["residual_rms"]
            statuses = res["statuses"]
            known_run = reach.get((kind, f))
            if known_run is not None:
                runs[(kind, f.kind + " (known from the start)")] = known_run["residual_rms"]
            rows.append(dict(fault=f.kind, label=f.label(), reconstructor=kind,
                             actions="; ".join(f"{w} (step {s})" for s, w in res["actions"]) or "-",
                             refused=int(sum(v for s, v in statuses.items() if s in REFUSED)),
                             lock_resets=int(statuses.get("lock_reset", 0)), strehl=res["strehl"],
                             strehl_lost=ref["strehl"] - res["strehl"],
                             recover=_recovery(res["residual_rms"], f,
                                               reachable=None if known_run is None else known_run["residual_rms"]),
                             reachable_strehl=None if known_run is None else known_run["strehl"],
                             identified=[dict(step=t, shift=fi["shift"], misfit=fi["misfit"],
                                              misfit_zero=fi["misfit_zero"], stuck=st)
                                         for t, fi, st in res["identified"]],
                             non_finite_commands=res["non_finite_commands"] +
                             (0 if known_run is None else known_run["non_finite_commands"])))
    return {"config": {k: v for k, v in asdict(cfg).items() if k != "layers"},
            "reconstructors": dict(reconstructors), "faults": [asdict(f) for f in faults],
            "rows": rows, "runs": {f"{k}|{f}": v for (k, f), v in runs.items()},
            "seconds": time.perf_counter() - t0}


def fault_markdown(table: dict) -> str:
    lines = ["| fault | reconstructor | frames refused | lock resets | Strehl | Strehl lost | "
             "frames to recover | supervisor |",
             "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in table["rows"]:
        rec = "never" if r["recover"] is None else str(r["recover"])
        if r.get("reachable_strehl") is not None:
            rec += f" (to the reachable level, Strehl {r['reachable_strehl']:.3f})"
        lines.append(f"| {r['label']} | {r['reconstructor']} | {r['refused']} | {r['lock_resets']} | "
                     f"{r['strehl']:.3f} | {r['strehl_lost']:+.3f} | {rec} | {r['actions']} |")
    return "\n".join(lines)


def write_fault_outputs(table: dict, out_dir) -> list:
    """faults.csv, faults.md, faults.json and the figure faults.png."""
    from ..plots import fault_figure

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    keys = ["fault", "label", "reconstructor", "refused", "lock_resets", "strehl", "strehl_lost", "recover",
            "reachable_strehl", "non_finite_commands", "actions"]
    with open(out / "faults.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(table["rows"])
    (out / "faults.md").write_text(fault_markdown(table) + "\n")
    js = dict(table, runs={k: np.asarray(v).tolist() for k, v in table["runs"].items()})
    (out / "faults.json").write_text(json.dumps(js, indent=1, default=str))
    fig = fault_figure(table, out / "faults.png")
    return [out / "faults.csv", out / "faults.md", out / "faults.json", fig]
