"""Cost per NOPE iteration of the calibrated real-time model against the detector model,
measured in one run (docs/spec.md section 4.10).

The real-time path is the pipeline (float32): ``Pipeline.process(frame)`` with K NOPE
iterations per frame, on the detector-sampled model and on a calibrated model
(:mod:`fwfs_rt.calibrated`) of 1, 2 and 4 channels (the cost depends on the channel
count, not on the fitted values: the 2- and 4-channel models here are the fit's
sub-pixel start). Per-iteration time = (median time at K - median time at 2) / (K - 2), so
the seed, the preprocessing and Python's call overhead cancel. Rounds interleave the models
(the machine is shared: timings are noisy); medians over rounds, and the spread.
Printed: microseconds per iteration and the ratio to the detector model (target <= 2.5).

The same table measures the 2x phase-grid model (docs/spec.md 4.11, ``--model fine2``):
NOPE in command space on the optics at twice the detector sampling, float32, in its
real-time form (``FineModel``, fine_model.hpp) and, for reference, the same operator as
``CommandModel`` (command_model.hpp), both through the core's NOPE call on a frame
already scaled (per-iteration = (t(K) - t(2)) / (K - 2), and the same for the
detector pipeline's rows, so every row's fixed costs cancel alike).

The fixed-step option (``step="fixed"``: no step derivative, 4 of the 6 transform
applications of an iteration) gets its own row, its step calibrated on calibration frames
apart from the timed ones (the step on a half-decade grid, then a quarter-octave one,
minimising the median residual after 20 iterations from the MVM seed), and its
convergence cost is measured on the timed frames: its residual after 20 iterations
against steepest descent's, and the iterations each rule needs for 99 % of steepest
descent's residual reduction in 20.

A second table puts the design that the measured mismatch points to (docs/spec.md 4.10:
the mirror's phase on a finer grid) beside it: NOPE in command space on the optics at
``m = 1`` and ``m = 2`` times the detector sampling (``OversampledNope``, float64, its
C++ ``CommandModel``), against detector-model NOPE through the same Python API
(``NopeReconstructor``, float64), per iteration = (t(20) - t(2)) / 18.

The sub-pixel phase model (docs/spec.md 4.12, ``--model subpixel``: the optics on the
detector grid, the mirror's phase at the 2 x 2 fine points of each pixel) has its rows in
the first table: its real-time form (``SubpixelModel``, subpixel_model.hpp) through the
core's NOPE call, float32, as the fine2 rows, with steepest descent and with a fixed step
(calibrated and its convergence measured as fine2's, on the same frames).
``--first-table`` prints that table and the fixed steps' convergence lines alone (no
Python-API table, no floor).

Run::

    .venv/bin/python bench/bench_model.py [--rounds 15] [--calls 200] [--subapertures 16] [--first-table]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fwfs_rt import _core
from fwfs_rt.calibrated import CalibratedModel, subpixel_start
from fwfs_rt.mirror import FriedDM
from fwfs_rt.pipeline import Pipeline
from fwfs_rt.pupil import disc_pupil
from fwfs_rt.sensor import Sensor
from fwfs_rt.sim.loop import FINE2_M, LoopSystem, Telescope


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--subapertures", type=int, default=16)
    ap.add_argument("--first-table", action="store_true", help="the per-iteration table alone")
    a = ap.parse_args()
    system = LoopSystem(Telescope(subapertures=a.subapertures))
    mvm = system.linear("mvm", 3e-2, calibration="model")
    T0 = np.fft.ifftshift(system.model.mask_set.masks[0])
    sensors = {"detector": system.model}
    for nc in (1, 2, 4):
        T = np.fft.fftshift(subpixel_start(T0, nc), axes=(1, 2))
        sensors[f"calibrated, {nc} channel{'s' if nc > 1 else ''}"] = CalibratedModel(T, system.model.pupil).sensor()
    rng = np.random.default_rng(0)
    frames = [system.instrument_frame(rng.normal(size=system.dm.actuators) * 0.5) for _ in range(8)]
    lo = 2
    calls = {(name, k): (lambda p: lambda i: p.process(frames[i % len(frames)]))(
                 Pipeline(s, system.dm, seed=mvm, iterations=k, dtype="float32"))
             for name, s in sensors.items() for k in (lo, a.iterations)}
    # the 2x phase-grid model: the core's call on flux-scaled float32 frames
    m, N, D = FINE2_M, system.telescope.N, a.subapertures
    fine = disc_pupil(m * N, m * D)
    fine_sensor = Sensor(fine, system.masks(m * N, m * D), dtype="float32")
    fine_dm = FriedDM(D, fine, active=system.dm.active, dtype="float32")
    c0 = np.zeros(system.dm.actuators, np.float32)
    out = np.empty_like(c0)
    cal_rng = np.random.default_rng(2)
    cal_frames = [system.instrument_frame(cal_rng.normal(size=system.dm.actuators) * 0.5) for _ in range(4)]
    det32 = Sensor(system.model.pupil, system.model.mask_set, dtype="float32")
    chi32 = np.ascontiguousarray(fine, dtype=np.float32)

    def fine2(k, **opts):
        return _core.FineNopeF32(fine_dm._core, fine_sensor._core, m, 0.01, k, **opts)

    def subpixel(k, **opts):
        return _core.SubpixelNopeF32(fine_dm._core, det32._core, m, chi32, 0.01, k, **opts)

    steps = {"fine2": calibrate_fixed_step(fine2, mvm, cal_frames, a.iterations),
             "subpixel": calibrate_fixed_step(subpixel, mvm, cal_frames, a.iterations)}
    variants = [("2x phase grid (fine2), FineModel", fine2),
                (f"2x phase grid (fine2), FineModel, fixed step {steps['fine2']:.3g}",
                 lambda k: fine2(k, step="fixed", fixed_step=steps["fine2"])),
                ("2x phase grid, CommandModel",
                 lambda k: _core.CommandNopeF32(fine_dm._core, fine_sensor._core, m, 0.01, k)),
                ("sub-pixel phase (subpixel), SubpixelModel", subpixel),
                (f"subpixel, fixed step {steps['subpixel']:.3g}",
                 lambda k: subpixel(k, step="fixed", fixed_step=steps["subpixel"]))]
    for label, make in variants:
        sensors[label] = None
        for k in (lo, a.iterations):
            c = make(k)
            flux = np.empty((N, N), np.float32)
            c.frame(c0, flux)
            scaled = [np.ascontiguousarray(f * (flux.sum() / f.sum()), dtype=np.float32) for f in frames]
            c.set_prior_centre(c0)
            calls[(label, k)] = (lambda c, sc: lambda i: c.reconstruct(sc[i % len(sc)], c0, out, None))(c, scaled)
    times = {key: [] for key in calls}
    for _ in range(a.rounds):
        for key, f in calls.items():
            t0 = time.perf_counter()
            for i in range(a.calls):
                f(i)
            times[key].append((time.perf_counter() - t0) / a.calls)
    per_it = {name: (np.median(times[(name, a.iterations)]) - np.median(times[(name, lo)])) / (a.iterations - lo)
              for name in sensors}
    spread = {name: (np.percentile(times[(name, a.iterations)], 90) - np.percentile(times[(name, a.iterations)], 10))
              / (a.iterations - lo) for name in sensors}
    print(f"N = {system.telescope.N}, D = {a.subapertures}, float32, per iteration = (t({a.iterations}) - t({lo})) / "
          f"{a.iterations - lo}, {a.rounds} rounds x {a.calls} calls, interleaved")
    print("| model | us per NOPE iteration (median) | 10-90 % spread [us] | ratio to detector |")
    print("|---|---|---|---|")
    for name in sensors:
        print(f"| {name} | {per_it[name] * 1e6:.1f} | {spread[name] * 1e6:.1f} | "
              f"{per_it[name] / per_it['detector']:.2f} |")

    for name, make in (("fine2", fine2), ("subpixel", subpixel)):
        step = steps[name]
        s0, sd, fx, r_sd, r_fx = convergence(make, mvm, frames, a.iterations, step)
        print(f"\n{name}: fixed step {step:.3g} (calibrated on 4 other frames) against steepest descent, from the "
              f"MVM seed, on the {len(frames)} timed frames: residual after {a.iterations} iterations "
              f"{np.median(fx / sd):.4f}x steepest descent's (median; {np.min(fx / sd):.4f}-{np.max(fx / sd):.4f}; "
              f"the seed's {np.median(s0 / sd):.3f}x); iterations to 99 % of steepest descent's residual reduction "
              f"in {a.iterations}: steepest descent median {np.median(r_sd):.0f} "
              f"({np.min(r_sd):.0f}-{np.max(r_sd):.0f}), fixed step {np.median(r_fx):.0f} "
              f"({np.min(r_fx):.0f}-{np.max(r_fx):.0f}; {3 * a.iterations} = not reached)")
    if a.first_table:
        return

    from fwfs_rt.reconstructors import NopeReconstructor, OversampledNope

    lo, hi = 2, a.iterations
    recs = {"detector (NopeReconstructor)": lambda k: NopeReconstructor(mvm, iterations=k, prior=0.1)}
    for m in (1, 2):
        recs[f"command space, m = {m} (OversampledNope)"] = \
            lambda k, m=m: OversampledNope(mvm, system.masks, m=m, iterations=k)
    built = {(name, k): make(k) for name, make in recs.items() for k in (lo, hi)}
    times = {key: [] for key in built}
    for _ in range(a.rounds):
        for key, r in built.items():
            t0 = time.perf_counter()
            for i in range(max(1, a.calls // 10)):
                r.reconstruct(frames[i % len(frames)])
            times[key].append((time.perf_counter() - t0) / max(1, a.calls // 10))
    per_it = {name: (np.median(times[(name, hi)]) - np.median(times[(name, lo)])) / (hi - lo) for name in recs}
    # the floor of any exact 2x model: the optics' own transforms on the 2x grid against the
    # detector grid, the core's calls on preallocated float32 arrays: t(derivative) -
    # t(intensity) is one application of I'(phi) (an FFT pair and the pointwise products;
    # the phase set-up and the call overhead cancel)
    rng = np.random.default_rng(1)
    pairs = {}
    for k, (sen, n) in {"detector grid": (det32, N), "2x grid": (fine_sensor, m * N)}.items():
        phi = np.ascontiguousarray(rng.normal(size=(n, n)), dtype=np.float32)
        o = np.empty((n, n), np.float32)
        pairs[(k, "derivative")] = (lambda sen, phi, o: lambda: sen._core.derivative(phi, phi, o))(sen, phi, o)
        pairs[(k, "intensity")] = (lambda sen, phi, o: lambda: sen._core.intensity(phi, o))(sen, phi, o)
    t = {k: [] for k in pairs}
    for _ in range(a.rounds):
        for k, f in pairs.items():
            t0 = time.perf_counter()
            for _ in range(a.calls):
                f()
            t[k].append((time.perf_counter() - t0) / a.calls)
    one = {g: np.median(t[(g, "derivative")]) - np.median(t[(g, "intensity")]) for g in ("detector grid", "2x grid")}
    print(f"\nfloor: one derivative I'(phi) h of the optics (float32) on the 2x grid costs "
          f"{one['2x grid'] / one['detector grid']:.2f}x that on the detector grid "
          f"({one['2x grid'] * 1e6:.1f} against {one['detector grid'] * 1e6:.1f} us)")

    print()
    print("| model (Python API, float64) | us per NOPE iteration (median) | ratio to detector |")
    print("|---|---|---|")
    base = per_it["detector (NopeReconstructor)"]
    for name in recs:
        print(f"| {name} | {per_it[name] * 1e6:.1f} | {per_it[name] / base:.2f} |")


def _runs(make, mvm, frames, k, **opts):
    """NOPE on a command-space model (``make(k, **opts)``: the core's float32 solver) from
    the MVM seed (also the prior's centre), frames scaled to the model's flux: each frame's
    residual norms (k + 1 values at most) and status."""
    core = make(k, **opts)
    N = frames[0].shape[0]
    na = mvm.reconstruct(frames[0]).shape[0]
    flux = np.empty((N, N), np.float32)
    core.frame(np.zeros(na, np.float32), flux)
    out = np.empty(na, np.float32)
    runs = []
    for f in frames:
        c0 = np.ascontiguousarray(mvm.reconstruct(f), dtype=np.float32)
        core.set_prior_centre(c0)
        s = np.ascontiguousarray(f * (flux.sum() / f.sum()), dtype=np.float32)
        _, status, norms = core.reconstruct(s, c0, out, None)
        runs.append((np.asarray(norms), status))
    return runs


def calibrate_fixed_step(make, mvm, frames, k):
    """The fixed step minimising the median residual after k iterations on `frames`: a
    half-decade grid over 1e-8 .. 1e4, then quarter octaves around its best."""
    def cost(w):
        runs = _runs(make, mvm, frames, k, step="fixed", fixed_step=float(w))
        return np.median([n[-1] if st == "completed" and np.isfinite(n[-1]) else np.inf for n, st in runs])
    coarse = 10.0 ** np.arange(-8.0, 4.01, 0.5)
    best = coarse[int(np.argmin([cost(w) for w in coarse]))]
    fine = best * 2.0 ** np.arange(-2.0, 2.01, 0.25)
    return float(fine[int(np.argmin([cost(w) for w in fine]))])


def convergence(make, mvm, frames, k, step):
    """The seed's residual, steepest descent's and the fixed step's after k iterations, and
    the iterations each needs (up to 3 k) for 99 % of steepest descent's residual
    reduction in k iterations (the residual ends on the model's mismatch floor, so
    reaching steepest descent's exact value is a matter of its last digits)."""
    steepest = _runs(make, mvm, frames, 3 * k + 1)
    fixed = _runs(make, mvm, frames, 3 * k + 1, step="fixed", fixed_step=step)
    s0 = np.array([n[0] for n, _ in steepest])
    sd = np.array([n[k] for n, _ in steepest])
    fx = np.array([n[k] for n, _ in fixed])
    target = sd + 0.01 * (s0 - sd)

    def reach(runs):
        return np.array([next((i for i, v in enumerate(n) if v <= t), 3 * k) for (n, _), t in zip(runs, target)])
    return s0, sd, fx, reach(steepest), reach(fixed)


if __name__ == "__main__":
    main()
