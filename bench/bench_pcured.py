"""PCuReD's preprocessings against the MVM and FFTW's floor, every ratio measured in one run.

For a 4-sided pyramid with n = 16, 32, 48 and 74 subapertures across (pupil of n
detector pixels, N = 48, 80, 112, 160), float32, single thread, each call timed in C++:

* PCuReD with the local taps (9 taps, ``preprocessing="taps"``),
* PCuReD with the row-global preprocessing (``preprocessing="row-global"``) of width
  w = 0 and w = 1 (each chord's differences from its own row, or also the rows either
  side, of sx and sy; docs/spec.md 9.2),
* the MVM on the slopes signal (actuators x 2 n_pupil) and on the full frame
  (actuators x N^2): one float gemv each,
* FFTW's own best plan of one N x N forward transform (``_core.FftwBestF32``,
  FFTW_MEASURE): the machine's floor, so that the ratios carry across machines,
* the real-time pipeline (``fwfs_rt.Pipeline``, no NOPE iteration) seeded by the
  row-global PCuReD of width 1, from its calibration (the packed operators of the
  calibration file, docs/calibration_file.md): a whole frame, preprocessing, slopes,
  reference, PCuReD and the integrator.

The times do not depend on the operators' values (dense products and the recorded
CuReD schedule: no branch on the data), so the row operators and the MVM matrices are
random of the calibrated shapes (a calibrated 74 x 74 row-global operator takes ~10^4
training phases, a full-frame MVM ~1 GB). Every subject of a size is timed in
alternating blocks of 10 calls (the machine is shared: all see the same load), in each
of ``--rounds`` rounds; the table gives medians over all calls, the ratios the median
over rounds with the spread (min - max) between rounds. Printed: time per call and per
actuator, each PCuReD against the slopes MVM and against the FFT floor, and the growth
of the time per actuator from 16 to 74 subapertures. Run::

    .venv/bin/python bench/bench_pcured.py [--calls 400] [--rounds 3] [--quick]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

import fwfs_rt
from fwfs_rt import _core

CASES = [(16, 48), (32, 80), (48, 112), (74, 160)]
SUBJECTS = ("taps", "rows w=0", "rows w=1", "mvm slopes", "mvm full", "fft", "pipeline rows w=1")


def race(subjects, calls, block=10):
    """name -> per-call times [ns] of `calls` calls each, timed in round-robin blocks."""
    out = {k: [] for k in subjects}
    for _ in range(max(1, calls // block)):
        for k, f in subjects.items():
            out[k].append(np.asarray(f(block)))
    return {k: np.concatenate(v).astype(np.float64) for k, v in out.items()}


def setup(n, N, rng):
    pupil = fwfs_rt.disc_pupil(N, n)
    sensor = fwfs_rt.Sensor(pupil, fwfs_rt.masks.pyramid(N, N // 4), dtype="float32")
    dm = fwfs_rt.FriedDM(n, pupil, dtype="float32")
    pc = fwfs_rt.PCuReD(sensor, dm, taps="derived", training=2, photons=None)
    frame = sensor.intensity(0.1 * rng.normal(size=(N, N)) * pupil)
    sx, sy = (np.ascontiguousarray(s, np.float32) for s in pc._slopes(frame))
    args = (pc.n, [int(v) for v in pc._valid.ravel()], [int(v) for v in pc._grid_index], [1.0], [1.0], 1)
    rows = {}
    for w in (0, 1):
        core = _core.PCuReDF32(*args)
        shape = (n, n, 2, 2 * w + 1, n)
        core.set_row_operators(rng.normal(size=shape), rng.normal(size=shape))
        rows[w] = core
    na = dm.actuators
    f32 = np.ascontiguousarray(frame, np.float32)
    full = _core.MVMF32(N, "full-frame")
    full.set_reconstructor(rng.normal(size=(na, full.signal_length)).astype(np.float32),
                           np.zeros(full.signal_length, np.float32))
    slopes = _core.MVMF32(N, "slopes", sensor.geometry_core())
    slopes.set_reconstructor(rng.normal(size=(na, slopes.signal_length)).astype(np.float32),
                             np.zeros(slopes.signal_length, np.float32))
    best = _core.FftwBestF32(N, "measure")
    # the pipeline from a row-global calibration: random packed operators of this pupil's
    # chord sizes (a fitted 74 x 74 operator would need ~10^4 training phases)
    taps = fwfs_rt.Pipeline(sensor, dm, seed=pc, iterations=0, dtype="float32")
    cal = dict(taps.calibration)
    pc.row_width = 1
    sizes = [sum(pc._chord_outputs(c, axis)[0].size * pc._chord_inputs(c, axis)[0].size for c in range(n))
             for axis in (0, 1)]
    cal.update(row_width=1, row_x=rng.normal(size=sizes[0]), row_y=rng.normal(size=sizes[1]))
    pipe = fwfs_rt.Pipeline.from_calibration(cal)
    assert pipe.process(f32).status == "ok"
    subjects = {
        "taps": lambda c: pc._core.time_calls(sx, sy, c),
        "rows w=0": lambda c: rows[0].time_calls(sx, sy, c),
        "rows w=1": lambda c: rows[1].time_calls(sx, sy, c),
        "mvm slopes": lambda c: slopes.time_calls(f32, c),
        "mvm full": lambda c: full.time_calls(f32, c),
        "fft": lambda c: best.time_calls(c, 1, 0),
        "pipeline rows w=1": lambda c: pipe.time_calls(f32, c),
    }
    macs = {w: rows[w].row_operator_size for w in rows}
    return na, subjects, macs, slopes.signal_length


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--calls", type=int, default=400, help="calls per subject and round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    calls, rounds = (40, 2) if args.quick else (args.calls, args.rounds)
    rng = np.random.default_rng(0)
    cases = []
    for n, N in CASES:
        print(f"n = {n}: setting up ...", file=sys.stderr, flush=True)
        cases.append((n, N) + setup(n, N, rng))
    times = {n: {k: [] for k in SUBJECTS} for n, *_ in cases}
    for r in range(rounds):
        print(f"round {r + 1} / {rounds} ...", file=sys.stderr, flush=True)
        for n, N, na, subjects, macs, L in cases:
            for k, v in race(subjects, calls).items():
                times[n][k].append(v)

    def med(n, k):
        return float(np.median(np.concatenate(times[n][k]))) / 1e3          # [us]

    def ratio(n, a, b):
        per_round = [np.median(x) / np.median(y) for x, y in zip(times[n][a], times[n][b])]
        return float(np.median(per_round)), float(np.min(per_round)), float(np.max(per_round))

    print("## PCuReD's preprocessings, the MVM and FFTW's floor, float32, one thread, "
          "times per call [us] (medians, timed in C++)\n")
    print("| n | N | actuators | taps | rows w=0 | rows w=1 | MVM slopes | MVM full-frame | best FFT N^2 "
          "| pipeline, rows w=1 | row MACs w=0 / w=1 | rows w=1 per actuator [ns] "
          "| pipeline, rows w=1, per actuator [ns] |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, N, na, subjects, macs, L in cases:
        cells = " | ".join(f"{med(n, k):.1f}" for k in SUBJECTS)
        print(f"| {n} | {N} | {na} | {cells} | {macs[0]} / {macs[1]} | {med(n, 'rows w=1') * 1e3 / na:.0f} "
              f"| {med(n, 'pipeline rows w=1') * 1e3 / na:.0f} |")
    print("\n### Ratios (median over rounds, min - max)\n")
    print("| n | taps / MVM slopes | rows w=0 / MVM slopes | rows w=1 / MVM slopes | rows w=1 / MVM full-frame "
          "| rows w=1 / taps | taps / FFT | rows w=0 / FFT | rows w=1 / FFT | MVM slopes / FFT |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, *_ in cases:
        pairs = [("taps", "mvm slopes"), ("rows w=0", "mvm slopes"), ("rows w=1", "mvm slopes"),
                 ("rows w=1", "mvm full"), ("rows w=1", "taps"), ("taps", "fft"), ("rows w=0", "fft"), ("rows w=1", "fft"),
                 ("mvm slopes", "fft")]
        cells = " | ".join("{:.3f} ({:.3f} - {:.3f})".format(*ratio(n, a, b)) for a, b in pairs)
        print(f"| {n} | {cells} |")
    n0, n1 = cases[0][0], cases[-1][0]
    na0, na1 = cases[0][2], cases[-1][2]
    print(f"\n### Growth of the time per actuator, {n0} -> {n1} subapertures ({na1 / na0:.1f}x the actuators)\n")
    for k in ("taps", "rows w=0", "rows w=1", "mvm slopes", "pipeline rows w=1"):
        g = (med(n1, k) / na1) / (med(n0, k) / na0)
        print(f"- {k}: {med(n0, k) * 1e3 / na0:.0f} -> {med(n1, k) * 1e3 / na1:.0f} ns per actuator ({g:.1f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
